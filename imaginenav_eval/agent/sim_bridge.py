"""The runner's side of the agent loop: a simulator env seen through the agent's sensors, and the
privileged accessors (true views at any pose, shortest paths) that oracle components may use.

The agent works in the odometry frame (:mod:`imaginenav_eval.agent.types`); this module is the only
place that converts between it and the simulator's floor frame.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.poses import compose_pose, relative_pose
from imaginenav_eval.agent.types import Intrinsics

# the odometry frame's origin pose expressed in itself: at the start, facing +y
ODOM_START = np.array([0.0, 0.0, math.pi / 2])


def odom_to_floor(start_pose, pose_odom) -> np.ndarray:
    """Odometry-frame pose (x, y, yaw) → floor frame, given the episode's floor-frame start pose."""
    rel = relative_pose(ODOM_START, np.asarray(pose_odom, np.float64))
    return compose_pose(np.asarray(start_pose, np.float64), rel)


def floor_to_odom(start_pose, pose_floor) -> np.ndarray:
    """Floor-frame pose → odometry frame (the inverse of :func:`odom_to_floor`)."""
    rel = relative_pose(np.asarray(start_pose, np.float64), np.asarray(pose_floor, np.float64))
    return compose_pose(ODOM_START, rel)


class SimSensors:
    """The agent's 6-camera rig over a :class:`~imaginenav_eval.sim.env.NavEnv` (no steps spent)."""

    def __init__(self, env):
        self.env = env
        c = env.config
        self.intrinsics = Intrinsics(width=c.width, height=c.height, hfov_deg=c.hfov_deg,
                                     camera_height=c.camera_height, depth_range=tuple(c.depth_range))

    def panorama(self) -> dict:
        return self.env.panorama(outputs=("rgb", "depth", "semantic", "instance"))


class SimPrivileged:
    """Privileged access for oracle components; every caller names its use in ``privileged``."""

    def __init__(self, env):
        self.env = env
        self._follower = None
        self._follower_goal = None

    def to_floor(self, pose_odom) -> np.ndarray:
        return odom_to_floor(self.env.start_pose, pose_odom)

    def render_odom(self, pose) -> dict:
        p = np.asarray(pose, np.float64)
        if p.shape == (2,):
            p = np.array([p[0], p[1], math.pi / 2])
        fp = self.to_floor(p)
        x0, y0, x1, y1 = self.env.house.bounds  # imagined poses may lie outside the house
        fp[0] = min(max(fp[0], x0), x1)
        fp[1] = min(max(fp[1], y0), y1)
        return self.env.render_at(fp, 0.0, outputs=("rgb", "depth", "semantic", "instance"))

    def shortest_path_action(self, goal_xy, stop_distance: float = 0.25) -> int | None:
        """Next oracle action towards an odometry-frame point; None once within ``stop_distance``
        or when the point is unreachable (it is snapped to the nearest navigable cell first)."""
        from imaginenav_eval.sim.shortest_path import ShortestPathFollower

        g = np.asarray(goal_xy, np.float64)[:2]
        fg = self.to_floor(np.array([g[0], g[1], 0.0]))[:2]
        key = (round(float(fg[0]), 3), round(float(fg[1]), 3))
        if self._follower is None or self._follower_goal != key:
            grid = self.env.house.navgrid
            self._follower = ShortestPathFollower(grid, grid.point_field(float(fg[0]), float(fg[1])),
                                                  stop_distance=stop_distance)
            self._follower_goal = key
        here = self.env.house.navgrid.lookup(self._follower.field, self.env.pose[0], self.env.pose[1])
        if not np.isfinite(here):
            return None
        a = self._follower.next_action(self.env.pose)
        return None if a == 0 else a  # STOP from the follower means: reached
