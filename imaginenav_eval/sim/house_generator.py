"""The procedural house generator: ``generate_house(seed)`` lays out rooms, doors, materials and furniture.

``generate_house(seed, preset="standard")`` is deterministic: the same seed and preset (and
generator version) give the same rooms, doors, objects and therefore the same mesh and the same
frames. The data it returns is :mod:`imaginenav_eval.sim.house`'s.

Presets (:data:`PRESETS`): "standard" is the layout below (the houses of grid-train/val/test);
"large" is closer to HM3D's scale: 10-18 rooms of 2.5-7 m over about 2.4x the floor area, always a
corridor (often with a cross corridor, joined by an open archway), a second furniture pass per room
and free-standing clutter (small cabinets, side tables, a few plants and chairs). Both run the same
code; the standard preset draws exactly the random numbers it drew before presets existed.

Layout: a rectangular footprint is cut by binary space partitioning into 4-10 rooms of
2.5-6 m (sometimes with a 1.2-1.6 m hallway strip first); rooms that share at least 1.2 m of
wall are neighbours; a random spanning tree of neighbours (bathrooms kept as leaves) gets doors
(0.8-1.0 m) or open archways (1.2-2 m between living spaces), plus a few extra doors so houses
have loops. Furniture follows per-room templates, keeps the door zones clear, and is dropped
(last placed first) while it cuts the house in two; the navigation grid of that check is attached
to the house (``house.navgrid``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from imaginenav_eval.sim import check_preset, generator_version
from imaginenav_eval.sim import materials as M
from imaginenav_eval.sim import objects as O
from imaginenav_eval.sim.house import _EPS, Door, House, ObjectInstance, Room, WallSegment, parse_scene_id
from imaginenav_eval.sim.navgrid import NavGrid

MIN_ROOM = 2.5
MAX_ROOM = 6.0
_LIVING = {"living_room", "dining_room", "kitchen", "hallway"}


@dataclasses.dataclass(frozen=True)
class HousePreset:
    """The parameters of a house preset (see the module docstring)."""

    name: str
    rooms: tuple[int, int]  # target room count, inclusive (hallways count)
    room_area: tuple[float, float]  # footprint area per target room, m²
    aspect: tuple[float, float]  # footprint long side / short side
    max_room: float  # rooms longer than this are cut again (hallways are not)
    hallway_probability: float  # a corridor strip along the long side (houses of >= 5 rooms)
    cross_hallway_probability: float = 0.0  # each side of the corridor: a perpendicular corridor
    open_hallway_junctions: bool = False  # corridors meet through an archway as wide as their junction
    extra_furniture: bool = False  # a second pass of per-room furniture (_EXTRA_TEMPLATES)
    clutter_per_m2: float = 0.0  # Poisson mean of free-standing clutter tries per m² (not corridors, bathrooms)
    # weights of the rooms beyond living room, bathroom, bedroom, kitchen: bedroom, office, dining room
    # (0.2 after the first), bathroom, (unused)
    extra_room_weights: tuple[float, ...] = (3.0, 2.0, 2.0, 1.0, 0.0)
    small_bathrooms: bool = False  # extra bathrooms go to the smallest rooms (not to random ones)
    checked_placement: bool = False  # refuse each object that would cut the house (_Reach) instead of dropping
    rng_tag: int = 0  # appended to the seed of the layout stream (0: none, the standard stream)


PRESETS = {
    "standard": HousePreset("standard", rooms=(4, 10), room_area=(11.0, 17.0), aspect=(1.0, 1.6), max_room=MAX_ROOM,
                            hallway_probability=0.6),
    # HM3D-scale (README, "The simulator"): 10-18 rooms over 130-340 m² of footprint (about 2.4x the
    # standard's, 120-140 m² navigable on average), rooms up to 7 m, corridors, more furniture, clutter
    "large": HousePreset("large", rooms=(10, 18), room_area=(13.0, 19.0), aspect=(1.0, 1.8), max_room=7.0,
                         hallway_probability=1.0, cross_hallway_probability=0.5, open_hallway_junctions=True,
                         extra_furniture=True, clutter_per_m2=1 / 7.0, extra_room_weights=(3.0, 2.0, 2.0, 0.6, 0.0),
                         small_bathrooms=True, checked_placement=True, rng_tag=0x1A26E),
}


# --------------------------------------------------------------------------- floor plan


def _r1(v: float) -> float:
    return round(v * 10) / 10.0


def _split_rects(rng, width, height, n_target, preset: HousePreset = PRESETS["standard"]):
    rects: list[list] = []  # [x0, y0, x1, y1, is_hallway]
    base = [0.0, 0.0, width, height, False]
    long_is_x = width >= height
    long_len, short_len = (width, height) if long_is_x else (height, width)
    hw = _r1(rng.uniform(1.2, 1.6))
    max_room = preset.max_room
    if n_target >= 5 and short_len >= 2 * MIN_ROOM + hw and rng.random() < preset.hallway_probability:
        # max(): in floating point 6.6 - 2.5 - 1.6 is 2.4999999999999996, just below MIN_ROOM
        pos = _r1(rng.uniform(MIN_ROOM, max(MIN_ROOM, short_len - MIN_ROOM - hw)))
        if long_is_x:
            rects += [[0, 0, width, pos, False], [0, pos, width, pos + hw, True], [0, pos + hw, width, height, False]]
        else:
            rects += [[0, 0, pos, height, False], [pos, 0, pos + hw, height, True], [pos + hw, 0, width, height, False]]
        if preset.cross_hallway_probability > 0:
            rects = _cross_hallways(rng, rects, long_is_x, long_len, preset.cross_hallway_probability)
    else:
        rects.append(base)

    def can_split(r):
        return (not r[4]) and max(r[2] - r[0], r[3] - r[1]) >= 2 * MIN_ROOM

    def split(r):
        w, h = r[2] - r[0], r[3] - r[1]
        along_x = w >= h
        length = w if along_x else h
        cut = _r1(rng.uniform(MIN_ROOM, length - MIN_ROOM))
        if along_x:
            return [r[0], r[1], r[0] + cut, r[3], False], [r[0] + cut, r[1], r[2], r[3], False]
        return [r[0], r[1], r[2], r[1] + cut, False], [r[0], r[1] + cut, r[2], r[3], False]

    while True:
        too_big = [r for r in rects if not r[4] and max(r[2] - r[0], r[3] - r[1]) > max_room]
        if too_big:
            r = max(too_big, key=lambda r: max(r[2] - r[0], r[3] - r[1]))
        else:
            cands = [r for r in rects if can_split(r)]
            if len(rects) >= n_target or not cands:
                break
            r = max(cands, key=lambda r: (r[2] - r[0]) * (r[3] - r[1]) + rng.random())
        rects.remove(r)
        rects.extend(split(r))
    return rects


def _cross_hallways(rng, rects, long_is_x, long_len, probability):
    """Large preset: on each side of the corridor, with ``probability``, a perpendicular corridor
    from the main one to the outer wall (T or cross shapes, as in bigger homes)."""
    out = [rects[1]]
    for side in (rects[0], rects[2]):
        hw = _r1(rng.uniform(1.2, 1.6))
        x0, y0, x1, y1, _ = side
        depth = (y1 - y0) if long_is_x else (x1 - x0)
        if rng.random() >= probability or long_len < 2 * MIN_ROOM + hw or depth < 4.0:
            out.append(side)
            continue
        pos = _r1(rng.uniform(MIN_ROOM, max(MIN_ROOM, long_len - MIN_ROOM - hw)))
        if long_is_x:
            out += [[x0, y0, pos, y1, False], [pos, y0, pos + hw, y1, True], [pos + hw, y0, x1, y1, False]]
        else:
            out += [[x0, y0, x1, pos, False], [x0, pos, x1, pos + hw, True], [x0, pos + hw, x1, y1, False]]
    return out


def _assign_types(rng, rects, small_bathrooms: bool = False, extra_weights=(3.0, 2.0, 2.0, 1.0, 0.0)):
    n = len(rects)
    types = [None] * n
    for i, r in enumerate(rects):
        if r[4]:
            types[i] = "hallway"
    free = [i for i in range(n) if types[i] is None]
    free.sort(key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
    if free:
        types[free.pop(0)] = "living_room"
    if free:
        types[free.pop(-1)] = "bathroom"
    rng.shuffle(free)
    for t in ("bedroom", "kitchen"):
        if free:
            types[free.pop()] = t
    extra = ["bedroom", "office", "dining_room", "bathroom", "bedroom"]
    weights = np.array(extra_weights, dtype=float)
    drawn = []
    while free:
        t = extra[int(rng.choice(len(extra), p=weights / weights.sum()))]
        if small_bathrooms:
            drawn.append(t)
            free.pop()
        else:
            types[free.pop()] = t
        if t == "dining_room":
            weights[2] = 0.2
        if t == "office":
            weights[1] = 0.5
    if drawn:  # large preset: the extra bathrooms take the smallest of the remaining rooms
        rest = [i for i in range(n) if types[i] is None]
        by_area = sorted(rest, key=lambda i: (rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
        n_bath = drawn.count("bathroom")
        for i in by_area[:n_bath]:
            types[i] = "bathroom"
        others = [t for t in drawn if t != "bathroom"]
        for i, t in zip([i for i in rest if i not in by_area[:n_bath]], others):
            types[i] = t
    return types


def _shared_edges(rects):
    """Pairs of rooms sharing a boundary: (i, j, vertical, coord, s0, s1)."""
    out = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            a, b = rects[i], rects[j]
            for vertical, (ca, cb) in ((True, (a[2], b[0])), (True, (b[2], a[0])),
                                       (False, (a[3], b[1])), (False, (b[3], a[1]))):
                if abs(ca - cb) > _EPS:
                    continue
                if vertical:
                    s0, s1 = max(a[1], b[1]), min(a[3], b[3])
                else:
                    s0, s1 = max(a[0], b[0]), min(a[2], b[2])
                if s1 - s0 >= 1.2:
                    out.append((i, j, vertical, ca, s0, s1))
    return out


def _place_doors(rng, rects, types, preset: HousePreset = PRESETS["standard"]):
    edges = _shared_edges(rects)
    n = len(rects)

    def weight(e):
        i, j = e[0], e[1]
        w = 1.0
        if "hallway" in (types[i], types[j]):
            w *= 4.0
        if "living_room" in (types[i], types[j]):
            w *= 2.0
        return w

    start = types.index("hallway") if "hallway" in types else types.index("living_room")
    visited = {start}
    chosen = []
    while len(visited) < n:
        frontier = [e for e in edges if (e[0] in visited) != (e[1] in visited)]
        if not frontier:
            raise RuntimeError("floor plan is not connected")  # cannot happen with BSP
        w = []
        for e in frontier:
            inside = e[0] if e[0] in visited else e[1]
            ww = weight(e)
            if types[inside] == "bathroom":
                ww *= 0.02  # keep bathrooms as leaves
            w.append(ww)
        w = np.asarray(w)
        e = frontier[int(rng.choice(len(frontier), p=w / w.sum()))]
        chosen.append(e)
        visited.update((e[0], e[1]))
    for e in edges:
        if e in chosen or "bathroom" in (types[e[0]], types[e[1]]):
            continue
        if rng.random() < 0.25:
            chosen.append(e)
    doors = []
    for i, j, vertical, coord, s0, s1 in chosen:
        length = s1 - s0
        if preset.open_hallway_junctions and types[i] == types[j] == "hallway":
            # corridors meet in the open: an archway over all of their junction but the jambs
            doors.append(Door((i, j), vertical, coord, (round(s0 + 0.05, 2), round(s1 - 0.05, 2)), "archway"))
            continue
        arch = types[i] in _LIVING and types[j] in _LIVING and rng.random() < 0.5 and length >= 1.8
        if arch:
            width = _r1(rng.uniform(1.2, min(2.0, length - 0.5)))
        else:
            width = round(rng.uniform(0.8, 1.0), 2)
        lo, hi = s0 + 0.25, s1 - 0.25 - width
        start_s = round(rng.uniform(lo, hi), 2) if hi > lo else round((s0 + s1 - width) / 2, 2)
        doors.append(Door((i, j), vertical, coord, (start_s, start_s + width), "archway" if arch else "door"))
    return doors


def _wall_segments(rects):
    """Boundary lines split by which rooms lie on either side (None = outside)."""
    segs = []
    for vertical in (True, False):
        lo_i, hi_i = (0, 2) if vertical else (1, 3)  # coordinate of the line
        s_lo, s_hi = (1, 3) if vertical else (0, 2)  # span along the line
        coords = sorted({round(r[lo_i], 6) for r in rects} | {round(r[hi_i], 6) for r in rects})
        for c in coords:
            below = [(r[s_lo], r[s_hi], k) for k, r in enumerate(rects) if abs(r[hi_i] - c) < _EPS]
            above = [(r[s_lo], r[s_hi], k) for k, r in enumerate(rects) if abs(r[lo_i] - c) < _EPS]
            pts = sorted({p for iv in below + above for p in iv[:2]})
            cur = None
            for a, b in zip(pts[:-1], pts[1:]):
                m = (a + b) / 2
                left = next((k for s0, s1, k in below if s0 < m < s1), None)
                right = next((k for s0, s1, k in above if s0 < m < s1), None)
                if left is None and right is None:
                    if cur:
                        segs.append(cur)
                        cur = None
                    continue
                if cur and cur.rooms == (left, right) and abs(cur.span[1] - a) < _EPS:
                    cur.span = (cur.span[0], b)
                else:
                    if cur:
                        segs.append(cur)
                    cur = WallSegment(vertical, c, (a, b), (left, right))
            if cur:
                segs.append(cur)
    return segs


# --------------------------------------------------------------------------- furniture

_TEMPLATES = {
    # (category, probability, how many, placement)
    "living_room": [("sofa", 0.95, 1, "wall"), ("tv_monitor", 0.8, 1, "tv"), ("table", 0.6, 1, "center_small"),
                    ("plant", 0.7, 2, "corner"), ("shelf", 0.5, 1, "wall"), ("chair", 0.35, 1, "wall")],
    "kitchen": [("counter", 1.0, 2, "wall"), ("table", 0.6, 1, "dining"), ("cabinet", 0.4, 1, "wall"),
                ("plant", 0.3, 1, "corner")],
    "bedroom": [("bed", 1.0, 1, "wall"), ("wardrobe", 0.7, 1, "wall"), ("cabinet", 0.6, 1, "wall"),
                ("desk", 0.3, 1, "office"), ("plant", 0.35, 1, "corner"), ("tv_monitor", 0.15, 1, "tv")],
    "bathroom": [("toilet", 0.97, 1, "wall"), ("sink", 0.9, 1, "wall"), ("bathtub", 0.5, 1, "wall"),
                 ("cabinet", 0.25, 1, "wall"), ("plant", 0.15, 1, "corner")],
    "hallway": [("plant", 0.45, 1, "corner"), ("cabinet", 0.35, 1, "wall"), ("shelf", 0.2, 1, "wall")],
    "office": [("desk", 1.0, 1, "office"), ("shelf", 0.7, 1, "wall"), ("plant", 0.5, 1, "corner"),
               ("cabinet", 0.3, 1, "wall"), ("chair", 0.3, 1, "wall")],
    "dining_room": [("table", 1.0, 1, "dining"), ("cabinet", 0.5, 1, "wall"), ("plant", 0.6, 2, "corner"),
                    ("shelf", 0.3, 1, "wall")],
}

_SIZE_CHOICES = {
    "sofa": [(2.0, 0.9), (1.7, 0.85), (2.3, 0.95)],
    "bed": [(1.6, 2.05), (1.4, 2.0), (0.95, 2.0), (1.8, 2.1)],
    "table": [(1.4, 0.85), (1.2, 0.8), (1.6, 0.9)],
    "counter": [(2.2, 0.62), (1.6, 0.62), (2.6, 0.62)],
    "wardrobe": [(1.2, 0.6), (1.6, 0.6), (0.9, 0.6)],
    "cabinet": [(1.0, 0.45), (0.5, 0.4), (1.4, 0.45)],
    "shelf": [(0.9, 0.38), (1.2, 0.38)],
    "plant": [(0.42, 0.42), (0.34, 0.34), (0.5, 0.5)],
}


class _Placer:
    """Places furniture in one house, keeping door zones and other objects clear."""

    def __init__(self, rng, rooms, doors, variant_rng):
        self.rng = rng
        self.vrng = variant_rng
        self.rooms = rooms
        self.objects: list[ObjectInstance] = []
        self.reach: _Reach | None = None  # large preset, after the first pass: refuse objects that cut the house
        self.blocked: list[tuple[float, float, float, float]] = []
        for d in doors:
            a, b = d.span
            if d.vertical:
                self.blocked.append((d.coord - 1.0, a - 0.2, d.coord + 1.0, b + 0.2))
            else:
                self.blocked.append((a - 0.2, d.coord - 1.0, b + 0.2, d.coord + 1.0))

    def _free(self, bb, room, gap=0.06, ignore=()):
        ix0, iy0, ix1, iy1 = room.interior(0.01)
        if bb[0] < ix0 - _EPS or bb[1] < iy0 - _EPS or bb[2] > ix1 + _EPS or bb[3] > iy1 + _EPS:
            return False
        for z in self.blocked:
            if bb[0] < z[2] and bb[2] > z[0] and bb[1] < z[3] and bb[3] > z[1]:
                return False
        for o in self.objects:
            if o.id in ignore:
                continue
            q = o.bbox
            if bb[0] < q[2] + gap and bb[2] > q[0] - gap and bb[1] < q[3] + gap and bb[3] > q[1] - gap:
                return False
        return self.reach is None or self.reach.allows(bb)

    def _variant(self, category=None) -> dict:
        """One material per family for an instance, from its own random stream (so looks never
        change the layout)."""
        return {fam: names[int(self.vrng.integers(len(names)))] for fam, names in M.FAMILIES.items()}

    def _add(self, category, room, parts_local, position, rot, variant=None, support=None, z=0.0):
        variant = variant or self._variant()
        parts = O.rotate_parts(parts_local, rot, (position[0], position[1], z))
        resolved = [(lo, hi, variant.get(m, m)) for lo, hi, m in parts]
        used = sorted({variant[m] for _, _, m in parts if m in variant})
        bb = O.footprint(parts)
        if self.reach is not None:
            self.reach.add(bb)
        inst = ObjectInstance(len(self.objects) + 1, category, room.index, tuple(position), rot, bb, resolved,
                              "+".join(used), support)
        self.objects.append(inst)
        return inst

    def _size(self, category):
        opts = _SIZE_CHOICES.get(category)
        return opts[int(self.rng.integers(len(opts)))] if opts else None

    def wall(self, category, room, size=None, tries=30, gap=0.06):
        size = size or self._size(category)
        parts = O.model(category, size)
        variant = self._variant(category)
        lx0, ly0, lx1, ly1, _ = O.footprint(parts)
        w = lx1 - lx0
        ix0, iy0, ix1, iy1 = room.interior(0.02)
        for _ in range(tries):
            side = int(self.rng.integers(4))
            rot = (0, 2, 3, 1)[side]  # S wall: front +y; N: -y; W: +x; E: -x
            # the object's back (local y = ly0) touches the wall; it slides along the wall
            along = (ix0, ix1) if side in (0, 1) else (iy0, iy1)
            lo, hi = along[0] + w / 2, along[1] - w / 2
            if hi < lo:
                continue
            t = self.rng.uniform(lo, hi)
            across = {0: iy0 - ly0, 1: iy1 + ly0, 2: ix0 - ly0, 3: ix1 + ly0}[side]
            pos = (t, across) if side in (0, 1) else (across, t)
            bb = O.footprint(O.rotate_parts(parts, rot, (pos[0], pos[1], 0.0)))
            if self._free(bb, room, gap):
                return self._add(category, room, parts, pos, rot, variant)
        return None

    def corner(self, category, room):
        size = self._size(category)
        parts = O.model(category, size)
        ix0, iy0, ix1, iy1 = room.interior(0.04)
        lx0, ly0, lx1, ly1, _ = O.footprint(parts)
        hw, hd = (lx1 - lx0) / 2, (ly1 - ly0) / 2
        corners = [(ix0 + hw, iy0 + hd), (ix1 - hw, iy0 + hd), (ix0 + hw, iy1 - hd), (ix1 - hw, iy1 - hd)]
        order = self.rng.permutation(4)
        for k in order:
            pos = corners[k]
            bb = O.footprint(O.rotate_parts(parts, 0, (pos[0], pos[1], 0.0)))
            if self._free(bb, room):
                return self._add(category, room, parts, pos, 0, self._variant(category))
        return self.wall(category, room, size)

    def center(self, category, room, margin, size=None, tries=25, gap=0.3):
        size = size or self._size(category)
        parts = O.model(category, size)
        variant = self._variant(category)
        ix0, iy0, ix1, iy1 = room.interior(margin)
        for _ in range(tries):
            rot = int(self.rng.integers(2))
            pl = O.rotate_parts(parts, rot, (0.0, 0.0, 0.0))
            bx0, by0, bx1, by1, _ = O.footprint(pl)
            lo_x, hi_x = ix0 - bx0, ix1 - bx1
            lo_y, hi_y = iy0 - by0, iy1 - by1
            if hi_x < lo_x or hi_y < lo_y:
                return None
            pos = (self.rng.uniform(lo_x, hi_x), self.rng.uniform(lo_y, hi_y))
            bb = O.footprint(O.rotate_parts(parts, rot, (pos[0], pos[1], 0.0)))
            if self._free(bb, room, gap=gap):
                return self._add(category, room, parts, pos, rot, variant)
        return None

    def chairs_around(self, table, room, n_max):
        x0, y0, x1, y1, _ = table.bbox
        cparts = O.model("chair")
        variant = self._variant("chair")
        slots = []
        long_x = (x1 - x0) >= (y1 - y0)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        off = 0.23 + 0.02
        if long_x:
            for fx in ((-0.25, 0.25) if x1 - x0 > 1.0 else (0.0,)):
                slots.append(((cx + fx * (x1 - x0), y0 - off), 0))  # south side, facing +y (table)
                slots.append(((cx + fx * (x1 - x0), y1 + off), 2))
            slots += [((x0 - off, cy), 3), ((x1 + off, cy), 1)]
        else:
            for fy in ((-0.25, 0.25) if y1 - y0 > 1.0 else (0.0,)):
                slots.append(((x0 - off, cy + fy * (y1 - y0)), 3))
                slots.append(((x1 + off, cy + fy * (y1 - y0)), 1))
            slots += [((cx, y0 - off), 0), ((cx, y1 + off), 2)]
        placed = 0
        for k in self.rng.permutation(len(slots)):
            if placed >= n_max:
                break
            pos, rot = slots[k]
            # the chair's back is its local -y: a chair on the table's south side faces north (+y)
            bb = O.footprint(O.rotate_parts(cparts, rot, (pos[0], pos[1], 0.0)))
            if self._free(bb, room, gap=0.02, ignore=(table.id,)):
                self._add("chair", room, cparts, pos, rot, variant)
                placed += 1
        return placed

    def on_top(self, category, support, room, width):
        parts = O.model(category, (width, 0.25))
        sx0, sy0, sx1, sy1, sh = support.bbox
        cx, cy = (sx0 + sx1) / 2, (sy0 + sy1) / 2
        # push towards the support's back (the wall), i.e. opposite its front
        back = {0: (0, -1), 2: (0, 1), 3: (-1, 0), 1: (1, 0)}[support.rot]
        depth = (sy1 - sy0) if support.rot in (0, 2) else (sx1 - sx0)
        shift = max(0.0, depth / 2 - 0.12)
        pos = (cx + back[0] * shift, cy + back[1] * shift)
        return self._add(category, room, parts, pos, support.rot, support=support.id, z=sh)


def _place(pl, rng, room, category, how):
    """One template item ``(category, how)`` in ``room``."""
    if how == "wall":
        pl.wall(category, room)
    elif how == "corner":
        pl.corner(category, room)
    elif how == "center_small":
        pl.center(category, room, margin=0.7, size=(1.0, 0.6))
    elif how == "dining":
        t = pl.center("table", room, margin=0.75)
        if t is not None:
            pl.chairs_around(t, room, int(rng.integers(2, 7)))
    elif how == "office":
        desk = pl.wall("desk", room)
        if desk is not None:
            # chair in front of the desk, facing it
            fx, fy = {0: (0, 1), 2: (0, -1), 3: (1, 0), 1: (-1, 0)}[desk.rot]
            x0, y0, x1, y1, _ = desk.bbox
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            half = ((y1 - y0) if desk.rot in (0, 2) else (x1 - x0)) / 2
            pos = (cx + fx * (half + 0.27), cy + fy * (half + 0.27))
            rot = {0: 2, 2: 0, 3: 1, 1: 3}[desk.rot]
            cparts = O.model("chair")
            bb = O.footprint(O.rotate_parts(cparts, rot, (pos[0], pos[1], 0.0)))
            if pl._free(bb, room, gap=0.02):
                pl._add("chair", room, cparts, pos, rot, pl._variant("chair"))
            if rng.random() < 0.8:
                pl.on_top("tv_monitor", desk, room, width=0.55)
    elif how == "tv":
        cab = pl.wall("cabinet", room, size=(1.4, 0.45))
        if cab is not None:
            pl.on_top("tv_monitor", cab, room, width=float(rng.choice([0.9, 1.1, 1.3])))


# Large preset: a second pass per room (HM3D rooms hold more than the essentials) ...
_EXTRA_TEMPLATES = {
    "living_room": [("chair", 0.6, 2, "wall"), ("shelf", 0.5, 1, "wall"), ("plant", 0.5, 1, "corner"),
                    ("cabinet", 0.5, 1, "wall"), ("table", 0.3, 1, "center_small")],
    "kitchen": [("cabinet", 0.6, 1, "wall"), ("counter", 0.4, 1, "wall"), ("shelf", 0.3, 1, "wall"),
                ("plant", 0.3, 1, "corner")],
    "bedroom": [("chair", 0.4, 1, "wall"), ("shelf", 0.4, 1, "wall"), ("cabinet", 0.5, 1, "wall"),
                ("plant", 0.3, 1, "corner")],
    "bathroom": [("cabinet", 0.4, 1, "wall"), ("shelf", 0.2, 1, "wall")],
    "hallway": [("cabinet", 0.5, 1, "wall"), ("plant", 0.4, 1, "corner"), ("shelf", 0.3, 1, "wall")],
    "office": [("shelf", 0.5, 1, "wall"), ("cabinet", 0.5, 1, "wall"), ("chair", 0.4, 1, "wall"),
               ("plant", 0.3, 1, "corner")],
    "dining_room": [("cabinet", 0.5, 1, "wall"), ("shelf", 0.4, 1, "wall"), ("plant", 0.4, 1, "corner")],
}
# ... and free-standing clutter: (category, weight, footprint choices). Categories are the
# existing ones (semantic classes unchanged): boxes and low storage read as cabinets, side
# tables as tables; a few extra plants and chairs.
_CLUTTER = [
    ("cabinet", 0.45, [(0.5, 0.4), (0.6, 0.45), (0.4, 0.35)]),
    ("table", 0.3, [(0.55, 0.5), (0.7, 0.5), (0.5, 0.5)]),
    ("plant", 0.15, [(0.34, 0.34), (0.42, 0.42)]),
    ("chair", 0.1, [(0.46, 0.46)]),
]
_CLUTTER_ROOMS = {"living_room", "bedroom", "office", "dining_room", "kitchen"}  # not corridors


def _clutter(pl, rng, room, count):
    w = np.array([c[1] for c in _CLUTTER])
    for _ in range(count):
        category, _, sizes = _CLUTTER[int(rng.choice(len(_CLUTTER), p=w / w.sum()))]
        size = sizes[int(rng.integers(len(sizes)))]
        # 0.35 m from the walls, 0.55 m from other furniture (the agent, 0.36 m wide, passes)
        pl.center(category, room, margin=0.35, size=size, tries=10, gap=0.55)


def _furnish(pl, rng, rooms, preset: HousePreset) -> list[ObjectInstance]:
    _template_pass(pl, rng, rooms, _TEMPLATES)
    if preset.extra_furniture:
        _template_pass(pl, rng, rooms, _EXTRA_TEMPLATES)
    if preset.clutter_per_m2 > 0:
        for room in rooms:
            if room.type in _CLUTTER_ROOMS:
                _clutter(pl, rng, room, int(rng.poisson(room.area * preset.clutter_per_m2)))
    return pl.objects


def _template_pass(pl, rng, rooms, templates):
    for room in rooms:
        for category, prob, count, how in templates[room.type]:
            for _ in range(count):
                if rng.random() >= prob:
                    continue
                _place(pl, rng, room, category, how)


class _Reach:
    """Checked placement (large preset): the navigable cells and the main region of a house as
    furniture is added, so that an object which would cut the house is refused before it is placed
    (the standard preset drops furniture afterwards, last placed first, which in a 15-room house
    would take everything placed after the culprit with it).

    The cells are those of :meth:`NavGrid.from_house` exactly: the same rasterisation, and a cell
    is blocked when its centre lies within 4.1 cells (agent radius + half a cell) of an obstacle
    cell's centre, i.e. d² <= 16. An object is refused when it would cut more than
    ``STRAND_CELLS`` (0.25 m²) of free floor off the main region; door zones are kept clear of
    furniture anyway, so doors and rooms stay in the main region (the final grid checks it). The
    check is local (a 0.8 m margin round the object) unless the object splits a piece of the main
    region in that window in two, then global.
    """

    STRAND_CELLS = 100
    MARGIN = 16

    def __init__(self, house: House):
        from scipy import ndimage

        self._label = ndimage.label
        g = NavGrid.from_house(house)
        h, w = g.shape
        self.xs = g.origin[0] + (np.arange(w) + 0.5) * g.resolution
        self.ys = g.origin[1] + (np.arange(h) + 0.5) * g.resolution
        self.obstacles = g.obstacles.copy()
        self.navigable = g.navigable.copy()
        self.main = g.component == g.main_component
        reach = (g.agent_radius + g.resolution / 2) / g.resolution
        self.k = int(math.ceil(reach))
        self.reach2 = reach ** 2
        self._last = None
        self.ok = g.doors_connected(house)  # an empty plan is connected; if not, place nothing

    def _judge(self, bb):
        """(verdict, update) for adding ``bb``; update = (slices, new navigable, new main) or None."""
        c0, c1 = (int(v) for v in np.searchsorted(self.xs, [bb[0], bb[2]]))
        r0, r1 = (int(v) for v in np.searchsorted(self.ys, [bb[1], bb[3]]))
        if r1 <= r0 or c1 <= c0 or self.obstacles[r0:r1, c0:c1].all():
            return True, None
        h, w = self.navigable.shape
        m = self.k + self.MARGIN
        wr0, wr1, wc0, wc1 = max(r0 - m, 0), min(r1 + m, h), max(c0 - m, 0), min(c1 + m, w)
        # cells within the agent's reach of the new rectangle of obstacle cells (what the
        # distance transform of NavGrid.from_house gives for a rectangle)
        rr = np.arange(wr0, wr1)[:, None]
        cc = np.arange(wc0, wc1)[None, :]
        dr = np.maximum(np.maximum(r0 - rr, rr - (r1 - 1)), 0)
        dc = np.maximum(np.maximum(c0 - cc, cc - (c1 - 1)), 0)
        blocked = (dr * dr + dc * dc) < self.reach2
        win = (slice(wr0, wr1), slice(wc0, wc1))
        nav_w = self.navigable[win] & ~blocked
        main_w = self.main[win] & nav_w
        lab, _ = self._label(main_w)
        ring = np.zeros_like(main_w)
        ring[[0, -1], :] = ring[:, [0, -1]] = True
        ring_labels = np.unique(lab[ring & main_w])
        if len(ring_labels) == 0:
            return False, None
        # the pieces of the main region in the window before (a wall may cross the window): if no
        # piece falls apart into two that reach the window's edge, paths outside are untouched
        old_lab, _ = self._label(self.main[win])
        parents = [int(old_lab[lab == v][0]) for v in ring_labels]
        if len(set(parents)) == len(parents):
            keep = np.isin(lab, ring_labels)
            stranded = int(main_w.sum() - keep.sum())
            return stranded <= self.STRAND_CELLS, (win, nav_w, keep, None)
        # the object splits the window: is the main region still one piece outside it?
        main = self.main.copy()
        main[win] = main_w
        lab, n = self._label(main)
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        stranded = int(sizes.sum() - sizes.max())
        return stranded <= self.STRAND_CELLS, (win, nav_w, None, lab == int(np.argmax(sizes)))

    def allows(self, bb) -> bool:
        if not self.ok:
            return False
        verdict, update = self._judge(bb)
        self._last = (tuple(bb), update)
        return verdict

    def add(self, bb) -> None:
        if self._last is not None and self._last[0] == tuple(bb):
            update = self._last[1]
        else:  # an object placed without a check (a monitor on its cabinet)
            update = self._judge(bb)[1]
        self._last = None
        c0, c1 = (int(v) for v in np.searchsorted(self.xs, [bb[0], bb[2]]))
        r0, r1 = (int(v) for v in np.searchsorted(self.ys, [bb[1], bb[3]]))
        self.obstacles[r0:r1, c0:c1] = True
        if update is None:
            return
        win, nav_w, keep_w, main = update
        self.navigable[win] = nav_w
        if main is not None:
            self.main = main
        else:
            self.main[win] = keep_w


# --------------------------------------------------------------------------- assembly


def generate_house(seed: int, preset: str = "standard") -> House:
    """The house for ``seed`` made with ``preset`` (deterministic); see :data:`PRESETS`."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"house seed must be a non-negative integer, got {seed!r}")
    p = PRESETS[check_preset(preset)]
    stream = [int(seed), 0x1A61E] + ([p.rng_tag] if p.rng_tag else [])
    rng = np.random.default_rng(stream)
    lo, hi = p.rooms
    for _attempt in range(50):
        n_target = int(rng.integers(lo, hi + 1))
        area = n_target * rng.uniform(*p.room_area)
        aspect = rng.uniform(*p.aspect)
        width = _r1(max(2 * MIN_ROOM, math.sqrt(area * aspect)))
        height = _r1(max(MIN_ROOM, area / width))
        rects = _split_rects(rng, width, height, n_target, p)
        if lo <= len(rects) <= hi:
            break
    types = _assign_types(rng, rects, small_bathrooms=p.small_bathrooms, extra_weights=p.extra_room_weights)
    rooms = []
    for i, (r, t) in enumerate(zip(rects, types)):
        floors, walls = M.ROOM_MATERIALS[t]
        rooms.append(Room(i, t, tuple(float(v) for v in r[:4]), floors[int(rng.integers(len(floors)))],
                          walls[int(rng.integers(len(walls)))]))
    doors = _place_doors(rng, rects, types, p)
    walls = _wall_segments(rects)
    vstream = [int(seed), 0x7A21] + ([p.rng_tag] if p.rng_tag else [])
    pl = _Placer(rng, rooms, doors, np.random.default_rng(vstream))
    bounds = (0.0, 0.0, float(max(r[2] for r in rects)), float(max(r[3] for r in rects)))
    house = House(int(seed), rooms, doors, walls, [], bounds, generator_version(p.name), p.name)
    if p.checked_placement:
        pl.reach = _Reach(house)
    house.objects = _furnish(pl, rng, rooms, p)
    # standard: drops what cuts the house; checked placement left nothing to drop, so only the grid
    _ensure_connected(house)
    return house


def house_for_scene(scene_id: str) -> House:
    """The house a scene id names (``grid/house_000007.glb``, ``grid-large/house_000007.glb``)."""
    preset, seed = parse_scene_id(scene_id)
    return generate_house(seed, preset)


def _ensure_connected(house: House) -> None:
    """Drop furniture (last placed first) until every door is reachable in one region; attach the
    navigation grid of the result to the house."""
    while True:
        grid = NavGrid.from_house(house)
        if grid.doors_connected(house):
            house.navgrid = grid
            return
        removable = [o for o in house.objects if not any(p.support == o.id for p in house.objects)]
        if not removable:
            house.navgrid = grid  # what NavGrid.from_house(house) gives: nothing changed since
            return
        victim = removable[-1]
        house.objects = [o for o in house.objects if o.id != victim.id]
        house.objects = [dataclasses.replace(o, id=i + 1, support=_remap(o.support, house.objects))
                         for i, o in enumerate(house.objects)]


def _remap(support, objs):
    if support is None:
        return None
    for i, o in enumerate(objs):
        if o.id == support:
            return i + 1
    return None
