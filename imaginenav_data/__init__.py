"""imaginenav_data: trajectory schema, LeRobot/parquet I/O, pose maths and (O_t, P_t+T) pairs."""

__version__ = "0.1.0"
