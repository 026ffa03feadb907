"""Baselines beside the ImagineNav++ agent, all behind the same Agent protocol and sensors.

* ``random``: a random action each step (MOVE_FORWARD / TURN_LEFT / TURN_RIGHT), STOP with
  probability ``stop_probability`` per step (0.005: a 200-step mean). Seeded: the runner's
  per-episode seed (``seed()``), else ``spec.seed`` and the episode count, so a rerun repeats it.
* ``fbe``: frontier-based exploration (Yamauchi 1997; the paper's FBE row, a mapped method) on
  the odometry-frame occupancy map from depth + pose (:mod:`imaginenav_eval.agent.occupancy`),
  with the agent's detector and stopping rule: on each new exploration target it takes the
  6-view panorama into the map (the same free sensor the agent gets), picks the frontier cluster
  (free cells next to unknown ones) nearest by path, and drives to it with the geometric
  controller; once the detector sees the goal it drives there and STOPs within ``stop_distance``.
  A frontier it fails to reach is blacklisted. Privileged only through the detector it uses.

* ``oracle``: the simulator's shortest path to the goal (privileged): the upper bound.

One module each; the agents' table and the one factory are :mod:`imaginenav_eval.agents`.
"""

from imaginenav_eval.baselines.fbe import FBEAgent
from imaginenav_eval.baselines.oracle import OracleAgent
from imaginenav_eval.baselines.random import RandomAgent

__all__ = ["FBEAgent", "OracleAgent", "RandomAgent"]
