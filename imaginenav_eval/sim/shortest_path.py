"""Shortest-path actions on a geodesic distance field: the oracle expert's next action.

At each step the follower looks at the 12 headings the agent can reach by turning (30° apart,
starting from its current heading), and the geodesic distance it would have after one forward
step along each. It moves forward when the current heading is the best one, otherwise turns
towards the best heading the short way round, and calls STOP once within ``stop_distance``.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT


class ShortestPathFollower:
    def __init__(self, grid, field: np.ndarray, stop_distance: float = 0.0, step: float = 0.25,
                 turn_deg: float = 30.0):
        self.grid = grid
        self.field = field
        self.stop_distance = float(stop_distance)
        self.step = float(step)
        self.turn = math.radians(turn_deg)
        self.n_headings = int(round(2 * math.pi / self.turn))

    def heading_values(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Distance-to-goal after a forward step along yaw + k·turn, k = 0..n-1."""
        h = yaw + np.arange(self.n_headings) * self.turn
        vals = self.grid.lookup(self.field, x + self.step * np.cos(h), y + self.step * np.sin(h))
        return np.asarray(vals, np.float64)

    def next_action(self, pose) -> int:
        x, y, yaw = (float(v) for v in pose)
        here = self.grid.lookup(self.field, x, y)
        if here <= self.stop_distance:
            return STOP
        vals = self.heading_values(x, y, yaw)
        # prefer the smallest turn among (near-)equal best headings
        turns = np.minimum(np.arange(self.n_headings), self.n_headings - np.arange(self.n_headings))
        best_val = np.min(vals)
        if not math.isfinite(best_val) or best_val >= here - 1e-6:
            # no straight step helps (goal off the heading lattice, or a corner in the way):
            # look at where each step really ends, sliding included
            real = np.full(self.n_headings, np.inf)
            for k in range(self.n_headings):
                h = yaw + k * self.turn
                nx, ny, _ = self.grid.try_move(x, y, self.step * math.cos(h), self.step * math.sin(h))
                real[k] = self.grid.lookup(self.field, nx, ny)
            if np.min(real) < here - 1e-3:
                vals, best_val = real, float(np.min(real))
            elif here <= self.stop_distance + self.step:
                return STOP
            else:
                return TURN_LEFT
        score = vals + turns * 1e-4 + (vals > best_val + 0.02) * 1e3
        for k in np.argsort(score, kind="stable")[:4]:
            k = int(k)
            if not math.isfinite(vals[k]):
                break
            # verify the step really makes progress (corners can block the straight segment)
            h = yaw + k * self.turn
            nx, ny, _ = self.grid.try_move(x, y, self.step * math.cos(h), self.step * math.sin(h))
            if self.grid.lookup(self.field, nx, ny) < here - 1e-3:
                break
        else:
            k = int(np.argmin(score))
        if k == 0:
            return MOVE_FORWARD
        return TURN_LEFT if k <= self.n_headings // 2 else TURN_RIGHT
