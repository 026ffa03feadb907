"""An occupancy grid in the odometry frame, built from depth + pose only (what a robot has).

Shared by the geometric controller (:mod:`imaginenav_eval.agent.controller`) and the FBE baseline
(:mod:`imaginenav_eval.baselines`). No simulator information enters it.

Integration of one depth image (vectorised numpy, ~1 ms at 128×128):

* every ``stride``-th pixel is unprojected with the pinhole intrinsics (z-depth, camera pitch
  from the observation) into the odometry frame;
* points at heights ``min_height``..``max_height`` above the floor are obstacles (the floor below,
  door lintels and the ceiling above are not); pixels reading the sensor's far limit are "nothing
  within range" and mark no obstacle;
* free space: every image column is a vertical plane through the camera at zero pitch, so per
  column the nearest obstacle's horizontal range bounds the free floor along that column's
  azimuth; the cells along the ray up to there (or up to ``free_range`` when the column sees no
  obstacle) become free. Obstacle cells stay obstacles (the world is static), so a grazing ray
  never erases a wall.
* cells never seen stay unknown.

The grid is a fixed ``size_m`` square around the episode start (48 m holds any generated house
whichever way the agent goes); computations run on the window of cells seen so far.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_eval.agent.types import N_VIEWS, VIEW_STEP, Intrinsics

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


class OccupancyMap:
    def __init__(self, intrinsics: Intrinsics | None = None, resolution: float = 0.05, size_m: float = 48.0,
                 min_height: float = 0.1, max_height: float = 1.5, stride: int = 2,
                 free_range: float | None = None):
        self.intr = intrinsics or Intrinsics()
        self.resolution = float(resolution)
        self.n = int(math.ceil(size_m / self.resolution))
        # world x (and y) of cell (0, 0)'s corner. The start (0, 0) sits 0.37 of a cell from a corner:
        # odometry positions are sums of 0.25 m steps at 30° multiples (often multiples of 0.025 m),
        # and points exactly on cell boundaries make look-ups flip between neighbours with rounding
        self.origin = -(self.n // 2 + 0.37) * self.resolution
        self.min_height, self.max_height = float(min_height), float(max_height)
        self.stride = max(1, int(stride))
        lo, hi = self.intr.depth_range
        # free space is trusted up to a bit short of the far limit (a far reading is "beyond")
        self.free_range = float(free_range) if free_range is not None else hi - 0.5
        self._far = hi - 1e-3
        self._near = lo + 1e-3
        self._rays = None
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        self.grid = np.zeros((self.n, self.n), np.uint8)
        self.window = None  # [r0, r1, c0, c1) of every cell touched so far
        self.updates = 0

    def to_cell(self, x, y):
        c = np.floor((np.asarray(x, np.float64) - self.origin) / self.resolution).astype(np.int64)
        r = np.floor((np.asarray(y, np.float64) - self.origin) / self.resolution).astype(np.int64)
        return r, c

    def cell_center(self, r, c):
        return (self.origin + (np.asarray(c) + 0.5) * self.resolution,
                self.origin + (np.asarray(r) + 0.5) * self.resolution)

    def _grow(self, r, c, pad: int = 0) -> None:
        if np.size(r) == 0:
            return
        r0, r1 = int(np.min(r)) - pad, int(np.max(r)) + 1 + pad
        c0, c1 = int(np.min(c)) - pad, int(np.max(c)) + 1 + pad
        if self.window is not None:
            w = self.window
            r0, r1, c0, c1 = min(r0, w[0]), max(r1, w[1]), min(c0, w[2]), max(c1, w[3])
        self.window = (max(r0, 0), min(r1, self.n), max(c0, 0), min(c1, self.n))

    def _keep(self, r, c):
        ok = (r >= 0) & (r < self.n) & (c >= 0) & (c < self.n)
        return r[ok], c[ok]

    # ------------------------------------------------------------------ integration
    def _ray_table(self, h: int, w: int):
        """Per sampled pixel: camera-frame direction (right, up, forward) per unit z-depth."""
        if self._rays is None or self._rays[0] != (h, w):
            intr = self.intr
            fx = (w / 2.0) / math.tan(math.radians(intr.hfov_deg) / 2.0)
            v, u = np.mgrid[0:h:self.stride, 0:w:self.stride]
            right = (u + 0.5 - w / 2.0) / fx
            up = (h / 2.0 - (v + 0.5)) / fx
            cols = np.arange(0, w, self.stride)
            col_az = -np.arctan((cols + 0.5 - w / 2.0) / fx)  # azimuth of each column (+ left)
            self._rays = ((h, w), right, up, col_az, (slice(0, h, self.stride), slice(0, w, self.stride)))
        return self._rays

    def integrate(self, depth: np.ndarray, pose, pitch: float = 0.0) -> None:
        """Add one depth image (H, W) float32 metres taken at odometry pose ``(x, y, yaw)``."""
        depth = np.asarray(depth, np.float32)
        h, w = depth.shape
        _, right, up, col_az, sl = self._ray_table(h, w)
        d = depth[sl].astype(np.float64)
        x, y, yaw = (float(v) for v in pose)
        cp, sp = math.cos(pitch), math.sin(pitch)
        # camera frame (right, up, forward) scaled by z-depth, then pitched about the right axis
        fwd_c, up_c, right_c = d, up * d, right * d
        fwd = fwd_c * cp - up_c * sp
        height = self.intr.camera_height + fwd_c * sp + up_c * cp
        # a reading of 0 is invalid (dropped by the depth noise model): neither a hit nor open space
        valid = np.isfinite(d) & (d > 0)
        hit = (d < self._far) & valid
        obst = hit & (height >= self.min_height) & (height <= self.max_height)
        cy_, sy_ = math.cos(yaw), math.sin(yaw)
        # floor frame: forward along yaw, right = (sin yaw, -cos yaw)
        wx = x + fwd * cy_ + right_c * sy_
        wy = y + fwd * sy_ - right_c * cy_
        # free space per column, up to the nearest obstacle's horizontal range
        hr = np.hypot(fwd, right_c)
        col_obst = np.where(obst, hr, np.inf).min(axis=0)
        if abs(pitch) < 1e-6:
            az_col = col_az
        else:  # pitched columns are not vertical planes any more; use the sampled points' azimuths
            az_col = np.arctan2(-right_c, fwd).mean(axis=0)
        # a column with no obstacle is free as far as it saw anything (floor, ceiling), and up to
        # free_range when some reading is beyond the sensor's far limit (open space)
        any_far = (valid & ~hit).any(axis=0)
        seen = np.where(hit, hr, 0.0).max(axis=0)
        reach = np.where(np.isfinite(col_obst), col_obst - self.resolution,
                         np.where(any_far, self.free_range, seen))
        reach = np.clip(reach, 0.0, self.free_range)
        steps = np.arange(0.0, self.free_range, self.resolution * 0.7)
        az = yaw + az_col
        mask = steps[None, :] <= reach[:, None]
        fx_ = x + steps[None, :] * np.cos(az)[:, None]
        fy_ = y + steps[None, :] * np.sin(az)[:, None]
        fr, fc = self._keep(*self.to_cell(fx_[mask], fy_[mask]))
        orr, occ = self._keep(*self.to_cell(wx[obst], wy[obst]))
        g = self.grid
        free_cells = g[fr, fc] != OCCUPIED
        g[fr[free_cells], fc[free_cells]] = FREE
        g[orr, occ] = OCCUPIED
        ar, ac = self.to_cell(x, y)
        self._grow(np.concatenate([fr, orr, [ar]]), np.concatenate([fc, occ, [ac]]))
        self.updates += 1

    def integrate_panorama(self, depth6: np.ndarray, pose) -> None:
        """Add a 6-view panorama's depth (6, H, W): view i looks 60°·i left of ``pose``."""
        x, y, yaw = (float(v) for v in pose)
        for i in range(min(N_VIEWS, len(depth6))):
            self.integrate(depth6[i], (x, y, yaw + VIEW_STEP * i))

    def mark_blocked(self, pose, distance: float = 0.25, width: float = 0.2) -> None:
        """A forward move that did not move: something the camera missed is in front (a bump)."""
        x, y, yaw = (float(v) for v in pose)
        d = 0.18 + self.resolution  # just beyond the agent's radius
        offs = np.linspace(-width / 2, width / 2, 5)
        px = x + d * math.cos(yaw) + offs * math.sin(yaw)
        py = y + d * math.sin(yaw) - offs * math.cos(yaw)
        r, c = self._keep(*self.to_cell(px, py))
        self.grid[r, c] = OCCUPIED
        self._grow(r, c)

    # ------------------------------------------------------------------ views of the map
    def region(self, points=(), pad_m: float = 1.0):
        """Window (r0, r1, c0, c1) covering everything seen plus ``points`` (x, y), padded."""
        rs, cs = [], []
        for p in points:
            r, c = self.to_cell(p[0], p[1])
            rs.append(int(r))
            cs.append(int(c))
        if self.window is not None:
            rs += [self.window[0], self.window[1] - 1]
            cs += [self.window[2], self.window[3] - 1]
        if not rs:
            return (0, 0, 0, 0)
        pad = int(math.ceil(pad_m / self.resolution))
        return (max(min(rs) - pad, 0), min(max(rs) + 1 + pad, self.n),
                max(min(cs) - pad, 0), min(max(cs) + 1 + pad, self.n))

    def blocked(self, win, radius: float) -> np.ndarray:
        """Cells of window ``win`` whose centre is within ``radius`` of an obstacle cell."""
        from scipy import ndimage

        r0, r1, c0, c1 = win
        occ = self.grid[r0:r1, c0:c1] == OCCUPIED
        if not occ.any():
            return occ
        dist = ndimage.distance_transform_edt(~occ) * self.resolution
        return dist < radius + self.resolution / 2

    def frontiers(self, win=None, min_cells: int = 4) -> list[dict]:
        """Frontier clusters: free cells next to unknown ones, grouped 8-connected.

        Each: ``centroid`` (x, y) of the cluster's cells, ``size`` (cells), ``cells`` (rows, cols) in
        grid coordinates."""
        from scipy import ndimage

        if win is None:
            win = self.region(pad_m=0.2)
        r0, r1, c0, c1 = win
        g = self.grid[r0:r1, c0:c1]
        free = g == FREE
        unknown = g == UNKNOWN
        near_unknown = ndimage.binary_dilation(unknown, structure=np.ones((3, 3), bool))
        front = free & near_unknown
        labels, n = ndimage.label(front, structure=np.ones((3, 3), bool))
        out = []
        if n == 0:
            return out
        rr, cc = np.nonzero(labels)
        lab = labels[rr, cc]
        order = np.argsort(lab, kind="stable")
        rr, cc, lab = rr[order], cc[order], lab[order]
        bounds = np.searchsorted(lab, np.arange(1, n + 2))
        for k in range(n):
            a, b = bounds[k], bounds[k + 1]
            if b - a < min_cells:
                continue
            r, c = rr[a:b] + r0, cc[a:b] + c0
            x, y = self.cell_center(r, c)
            out.append({"centroid": np.array([float(np.mean(x)), float(np.mean(y))]), "size": int(b - a),
                        "cells": (r, c)})
        return out

    def counts(self) -> dict:
        return {"free": int(np.count_nonzero(self.grid == FREE)),
                "occupied": int(np.count_nonzero(self.grid == OCCUPIED)),
                "updates": self.updates}


def plan_field(occ: OccupancyMap, goal_xy, agent_xy, radius: float = 0.18, pad_m: float = 2.0,
               whole_map: bool = False):
    """Geodesic distance field (m) to ``goal_xy`` over a window of the map (fast marching).

    The window is the box around the agent and the goal padded by ``pad_m`` (a local planner: a
    few ms), or everything seen so far with ``whole_map``. Obstacles inflated by ``radius`` are
    impassable; unknown cells are optimistically passable (the usual assumption of exploration
    planners); the agent's own disc is always passable (it stands there). A goal inside an
    obstacle moves to the nearest passable cell. Returns ``(field, win, goal_cell)``, ``field``
    over the window with inf where unreachable, or ``(None, win, None)`` if nothing is passable.
    """
    import skfmm
    from scipy import ndimage

    pts = [goal_xy, agent_xy]
    if whole_map:
        win = occ.region(pts, pad_m=pad_m)
    else:
        pad = int(math.ceil(pad_m / occ.resolution))
        r, c = occ.to_cell([p[0] for p in pts], [p[1] for p in pts])
        win = (max(int(r.min()) - pad, 0), min(int(r.max()) + 1 + pad, occ.n),
               max(int(c.min()) - pad, 0), min(int(c.max()) + 1 + pad, occ.n))
    r0, r1, c0, c1 = win
    blocked = occ.blocked(win, radius)
    h, w = blocked.shape
    ar, ac = occ.to_cell(agent_xy[0], agent_xy[1])
    ar, ac = int(ar) - r0, int(ac) - c0
    rr, cc = np.ogrid[0:h, 0:w]
    k = radius / occ.resolution
    passable = ~blocked | ((rr - ar) ** 2 + (cc - ac) ** 2 <= k * k)
    gr, gc = occ.to_cell(goal_xy[0], goal_xy[1])
    gr, gc = int(np.clip(gr - r0, 0, h - 1)), int(np.clip(gc - c0, 0, w - 1))
    if not passable[gr, gc]:
        if not passable.any():
            return None, win, None
        _, (ir, ic) = ndimage.distance_transform_edt(~passable, return_indices=True)
        gr, gc = int(ir[gr, gc]), int(ic[gr, gc])
    phi = np.ones((h, w))
    phi[gr, gc] = -1.0
    phi = np.ma.MaskedArray(phi, mask=~passable)
    field = np.full((h, w), np.inf)
    try:
        d = skfmm.distance(phi, dx=occ.resolution)
        field = np.where(passable, np.ma.filled(d, np.inf), np.inf).astype(np.float64)
        field = np.where(np.isfinite(field), np.maximum(field, 0.0) + occ.resolution / 2, np.inf)
    except ValueError:  # the goal's region is that one cell
        pass
    field[gr, gc] = 0.0
    return field, win, (gr + r0, gc + c0)
