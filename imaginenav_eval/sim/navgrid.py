"""The navigation grid: navigability, collisions with sliding, geodesic distances, view points.

A 5 cm occupancy grid is rasterised from the walls and the furniture footprints, then inflated
by the agent radius (0.18 m): a cell is navigable when its centre is at least ``radius`` from
every obstacle cell. Geodesic distances are computed with the fast marching method
(scikit-fmm) over the navigable cells, so they follow the continuous shortest path to within
about a cell (not the 8% over-estimate of an 8-connected grid).

Object view points follow Habitat's ObjectNav: navigable points within 1.0 m of the object
(distance from the point to the object's footprint) from which the object is in line of sight
on the floor plan (walls block it; furniture does not).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from imaginenav_eval.sim.house import wall_pieces

RESOLUTION = 0.05
AGENT_RADIUS = 0.18
VIEW_POINT_RADIUS = 1.0


@dataclasses.dataclass
class NavGrid:
    origin: tuple[float, float]  # world (x, y) of the corner of cell (0, 0)
    resolution: float
    walls: np.ndarray  # bool (H, W): wall cells (rows = y, cols = x)
    obstacles: np.ndarray  # bool (H, W): walls + furniture + outside the house
    navigable: np.ndarray  # bool (H, W): free for the agent's centre
    component: np.ndarray  # int32 (H, W): 0 = not navigable, k = connected region k
    main_component: int
    agent_radius: float = AGENT_RADIUS
    _fields: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_house(cls, house, resolution: float = RESOLUTION, agent_radius: float = AGENT_RADIUS) -> "NavGrid":
        from scipy import ndimage

        bx0, by0, bx1, by1 = house.bounds
        margin = 0.3
        origin = (bx0 - margin, by0 - margin)
        w = int(math.ceil((bx1 - bx0 + 2 * margin) / resolution))
        h = int(math.ceil((by1 - by0 + 2 * margin) / resolution))
        xs = origin[0] + (np.arange(w) + 0.5) * resolution
        ys = origin[1] + (np.arange(h) + 0.5) * resolution

        def rect_mask(x0, y0, x1, y1):
            c0, c1 = np.searchsorted(xs, [x0, x1])
            r0, r1 = np.searchsorted(ys, [y0, y1])
            return slice(r0, r1), slice(c0, c1)

        inside = np.zeros((h, w), bool)
        for r in house.rooms:
            inside[rect_mask(*r.rect)] = True
        walls = np.zeros((h, w), bool)
        for x0, y0, z0, x1, y1, z1, _seg in wall_pieces(house):
            if z0 <= 1e-6:  # lintels above doors do not block the floor
                walls[rect_mask(x0, y0, x1, y1)] = True
        obstacles = walls | ~inside
        for o in house.objects:
            x0, y0, x1, y1, _ = o.bbox
            obstacles[rect_mask(x0, y0, x1, y1)] = True
        # distance from each free cell centre to the nearest obstacle cell's boundary
        dist = ndimage.distance_transform_edt(~obstacles) * resolution - resolution / 2
        navigable = dist >= agent_radius
        labels, n = ndimage.label(navigable)
        if n == 0:
            raise RuntimeError(f"{house.scene_id}: no navigable space")
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        return cls(origin, resolution, walls, obstacles, navigable, labels.astype(np.int32),
                   int(np.argmax(sizes)), agent_radius)

    # ------------------------------------------------------------------ cells <-> world
    @property
    def shape(self) -> tuple[int, int]:
        return self.navigable.shape

    def to_cell(self, x, y):
        """(row, col) integer arrays of the cells holding world points (may be out of range)."""
        c = np.floor((np.asarray(x, np.float64) - self.origin[0]) / self.resolution).astype(np.int64)
        r = np.floor((np.asarray(y, np.float64) - self.origin[1]) / self.resolution).astype(np.int64)
        return r, c

    def cell_center(self, r, c):
        x = self.origin[0] + (np.asarray(c) + 0.5) * self.resolution
        y = self.origin[1] + (np.asarray(r) + 0.5) * self.resolution
        return x, y

    def in_bounds(self, r, c):
        h, w = self.shape
        return (r >= 0) & (r < h) & (c >= 0) & (c < w)

    def is_navigable(self, x, y):
        """Whether world point(s) lie on navigable cells (False outside the grid)."""
        r, c = self.to_cell(x, y)
        ok = self.in_bounds(r, c)
        if np.ndim(r) == 0:  # a scalar point: index only when it is on the grid (negative cells would wrap)
            return bool(ok) and bool(self.navigable[int(r), int(c)])
        out = np.zeros(np.shape(r), bool)
        out[ok] = self.navigable[r[ok], c[ok]]
        return out

    def segment_free(self, x0, y0, x1, y1) -> bool:
        """Whether the straight move from (x0, y0) to (x1, y1) stays on navigable cells."""
        n = max(2, int(math.ceil(math.hypot(x1 - x0, y1 - y0) / (self.resolution / 2))) + 1)
        t = np.linspace(0.0, 1.0, n)
        return bool(np.all(self.is_navigable(x0 + t * (x1 - x0), y0 + t * (y1 - y0))))

    def point_free(self, x: float, y: float) -> bool:
        """:meth:`is_navigable` of one point of Python floats, without numpy arrays (the same cell
        arithmetic, so the same answer; the noisy simulator's per-step tests)."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return bool(self.is_navigable(x, y))
        res = self.resolution
        c = math.floor((x - self.origin[0]) / res)
        r = math.floor((y - self.origin[1]) / res)
        h, w = self.navigable.shape
        return 0 <= r < h and 0 <= c < w and bool(self.navigable[r, c])

    def segment_clear(self, x0: float, y0: float, x1: float, y1: float) -> bool:
        """:meth:`segment_free` of one segment of Python floats, without numpy arrays: the same points
        (``np.linspace``'s ``i * (1 / (n - 1))``, the last exactly 1) and cells, so the same answer."""
        x0, y0, x1, y1 = float(x0), float(y0), float(x1), float(y1)
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
            return self.segment_free(x0, y0, x1, y1)
        res = self.resolution
        n = max(2, int(math.ceil(math.hypot(x1 - x0, y1 - y0) / (res / 2))) + 1)
        step = 1.0 / (n - 1)
        dx, dy = x1 - x0, y1 - y0
        ox, oy = self.origin[0], self.origin[1]
        nav = self.navigable
        h, w = nav.shape
        for i in range(n):
            t = i * step if i < n - 1 else 1.0
            c = math.floor((x0 + t * dx - ox) / res)
            r = math.floor((y0 + t * dy - oy) / res)
            if not (0 <= r < h and 0 <= c < w and nav[r, c]):
                return False
        return True

    # ------------------------------------------------------------------ motion
    def try_move(self, x: float, y: float, dx: float, dy: float) -> tuple[float, float, bool]:
        """Move by (dx, dy) with Habitat-like sliding. Returns (x', y', collided).

        The agent advances as far as it can along the motion (in tenths of the step); the
        remaining motion is then projected on the axis-aligned wall it hit (x, then y, or the
        other way round, whichever gets further) and applied as far as it stays navigable.
        """
        if self.segment_free(x, y, x + dx, y + dy):
            return x + dx, y + dy, False
        f = 0.0
        for k in range(9, 0, -1):
            if self.segment_free(x, y, x + dx * k / 10, y + dy * k / 10):
                f = k / 10
                break
        px, py = x + dx * f, y + dy * f
        rx, ry = dx * (1 - f), dy * (1 - f)
        best = (px, py)
        best_gain = 0.0
        for ax in (0, 1):
            mx, my = (rx, 0.0) if ax == 0 else (0.0, ry)
            for k in range(10, 0, -1):
                qx, qy = px + mx * k / 10, py + my * k / 10
                if self.segment_free(px, py, qx, qy):
                    gain = math.hypot(qx - px, qy - py)
                    if gain > best_gain + 1e-9:
                        best, best_gain = (qx, qy), gain
                    break
        return best[0], best[1], True

    # ------------------------------------------------------------------ regions
    def doors_connected(self, house) -> bool:
        """All doors' centre cells (nudged to the nearest navigable cell) in one region."""
        comps = set()
        for d in house.doors:
            cx, cy = d.center
            r, c = self.to_cell(cx, cy)
            rr, cc = self.nearest_navigable(int(r), int(c), max_radius=8)
            if rr is None:
                return False
            comps.add(int(self.component[rr, cc]))
        # and the bulk of every room belongs to that region (small pockets behind furniture are fine)
        for room in house.rooms:
            x0, y0, x1, y1 = room.rect
            r0, c0 = self.to_cell(x0, y0)
            r1, c1 = self.to_cell(x1, y1)
            sub = self.component[max(r0, 0):r1, max(c0, 0):c1]
            vals, counts = np.unique(sub[sub != 0], return_counts=True)
            if len(vals) == 0:
                return False
            comps.add(int(vals[np.argmax(counts)]))
        return len(comps) <= 1

    def nearest_navigable(self, r: int, c: int, max_radius: int = 20):
        h, w = self.shape
        for rad in range(max_radius + 1):
            r0, r1 = max(r - rad, 0), min(r + rad + 1, h)
            c0, c1 = max(c - rad, 0), min(c + rad + 1, w)
            sub = self.navigable[r0:r1, c0:c1]
            if sub.any():
                rr, cc = np.nonzero(sub)
                k = int(np.argmin((rr + r0 - r) ** 2 + (cc + c0 - c) ** 2))
                return int(rr[k] + r0), int(cc[k] + c0)
        return None, None

    def main_region(self) -> np.ndarray:
        """bool (H, W): the cells of the main region (made once; read-only, copy it to change it)."""
        return self._cached("main_region", lambda: self.component == self.main_component)

    def _cached(self, key, make):
        """A read-only array of this grid made once by ``make()`` (kept with the distance fields)."""
        a = self._fields.get(key)
        if a is None:
            a = make()
            a.setflags(write=False)
            self._fields[key] = a
        return a

    def sample_navigable(self, rng, n: int = 1, region: np.ndarray | None = None) -> np.ndarray:
        """``n`` random world points (x, y) at cell centres of ``region`` (default: main region)."""
        if region is None:  # the main region's cells, listed once (episode sampling draws thousands)
            rr = self._cached("main_rows", lambda: np.nonzero(self.main_region())[0])
            cc = self._cached("main_cols", lambda: np.nonzero(self.main_region())[1])
        else:
            rr, cc = np.nonzero(region)
        k = rng.integers(len(rr), size=n)
        x, y = self.cell_center(rr[k], cc[k])
        jitter = (rng.random((n, 2)) - 0.5) * self.resolution * 0.5
        return np.stack([x + jitter[:, 0], y + jitter[:, 1]], axis=1)

    # ------------------------------------------------------------------ geodesics
    def distance_field(self, sources: np.ndarray) -> np.ndarray:
        """Geodesic distance (m) from every cell to the nearest ``sources`` cell; inf if unreachable.

        ``sources`` is a bool mask; source cells off the navigable set are ignored.
        """
        import skfmm

        src = sources & self.navigable
        out = np.full(self.shape, np.inf)
        if not src.any():
            return out
        phi = np.where(src, -1.0, 1.0)
        # restrict to the regions that hold a source: fmm needs them connected to the front
        allowed = self.regions_of(src)
        if not (allowed & ~src).any():  # the sources fill their regions
            out[src] = 0.0
            return out
        phi_m = np.ma.MaskedArray(phi, mask=~allowed)
        d = np.ma.filled(skfmm.distance(phi_m, dx=self.resolution), np.inf)
        # outside the regions: inf; fmm measures from the zero contour half a cell outside the
        # sources: add it back; the sources: 0
        np.maximum(d, 0.0, out=d)
        d[~allowed] = np.inf
        d += self.resolution / 2
        d[src] = 0.0
        return d

    def regions_of(self, cells: np.ndarray) -> np.ndarray:
        """bool (H, W): the navigable cells of the regions that hold any of ``cells`` (navigable)."""
        comps = np.unique(self.component[cells])
        comps = comps[comps != 0]
        if len(comps) == 1 and comps[0] == self.main_component:
            return self.main_region()
        return np.isin(self.component, comps) & self.navigable

    def point_field(self, x: float, y: float) -> np.ndarray:
        return self._point_field(*self._snap(x, y))

    def _snap(self, x, y):
        r, c = self.to_cell(x, y)
        r, c = int(r), int(c)
        if not (self.in_bounds(r, c) and self.navigable[r, c]):
            r, c = self.nearest_navigable(r, c)
            if r is None:
                raise ValueError(f"point ({x:.2f}, {y:.2f}) is not near any navigable cell")
        return r, c

    def _point_field(self, r: int, c: int) -> np.ndarray:
        key = ("point", r, c)
        f = self._fields.get(key)
        if f is None:
            m = np.zeros(self.shape, bool)
            m[r, c] = True
            f = self.distance_field(m)
            f.setflags(write=False)
            if len(self._fields) > 256:
                self._fields.clear()
            self._fields[key] = f
        return f

    def lookup(self, field: np.ndarray, x, y):
        """Field value at world point(s) (inf off the grid / off navigable cells)."""
        r, c = self.to_cell(x, y)
        ok = self.in_bounds(r, c)
        if np.ndim(r) == 0:
            return float(field[r, c]) if ok else math.inf
        out = np.full(np.shape(r), np.inf)
        out[ok] = field[r[ok], c[ok]]
        return out

    def geodesic_distance(self, a, b) -> float:
        """Geodesic distance between two world points (x, y); inf if not connected."""
        return self.lookup(self.point_field(float(b[0]), float(b[1])), float(a[0]), float(a[1]))

    # ------------------------------------------------------------------ objects
    def segment_hits(self, x0, y0, x1, y1, mask: np.ndarray, steps: int) -> np.ndarray:
        """For segments (x0, y0) -> (x1, y1) (arrays of n), whether each of ``steps`` evenly spaced
        samples falls on a ``mask`` cell: bool (n, steps), False off the grid."""
        t = np.linspace(0.0, 1.0, steps)[None, :]
        x0, y0 = np.asarray(x0, np.float64), np.asarray(y0, np.float64)
        sx = x0[:, None] + t * (np.asarray(x1) - x0)[:, None]
        sy = y0[:, None] + t * (np.asarray(y1) - y0)[:, None]
        sr, sc = self.to_cell(sx, sy)
        ok = self.in_bounds(sr, sc)
        hits = np.zeros(sr.shape, bool)
        hits[ok] = mask[sr[ok], sc[ok]]
        return hits

    def view_point_mask(self, bbox, radius: float = VIEW_POINT_RADIUS) -> np.ndarray:
        """Navigable cells within ``radius`` of the footprint with a wall-free line of sight."""
        x0, y0, x1, y1 = bbox[:4]
        h, w = self.shape
        r0, c0 = self.to_cell(x0 - radius, y0 - radius)
        r1, c1 = self.to_cell(x1 + radius, y1 + radius)
        r0, c0 = max(int(r0), 0), max(int(c0), 0)
        r1, c1 = min(int(r1) + 1, h), min(int(c1) + 1, w)
        rr, cc = np.mgrid[r0:r1, c0:c1]
        px, py = self.cell_center(rr, cc)
        qx = np.clip(px, x0, x1)
        qy = np.clip(py, y0, y1)
        near = np.hypot(px - qx, py - qy) <= radius
        cand = near & self.navigable[r0:r1, c0:c1]
        out = np.zeros(self.shape, bool)
        if not cand.any():
            return out
        px, py, qx, qy = px[cand], py[cand], qx[cand], qy[cand]
        # aim slightly inside the footprint so the end point is not on a wall cell next to it
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        qx = qx + np.sign(cx - qx) * min(0.03, (x1 - x0) / 2)
        qy = qy + np.sign(cy - qy) * min(0.03, (y1 - y0) / 2)
        steps = int(math.ceil((radius + 0.1) / (self.resolution / 2))) + 1
        visible = ~self.segment_hits(px, py, qx, qy, self.walls, steps).any(axis=1)
        rr_c, cc_c = rr[cand][visible], cc[cand][visible]
        out[rr_c, cc_c] = True
        return out
