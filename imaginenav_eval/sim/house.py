"""The house data: rooms, doors, wall segments and objects, scene ids, and the geometry they imply.

A :class:`House` is plain data (what :func:`~imaginenav_eval.sim.house_generator.generate_house`
makes from a seed); :func:`wall_pieces` cuts the wall segments at the door openings (the solid
boxes that the navigation grid rasterises and the mesh draws), and :func:`build_mesh` turns a house
into the renderer's triangle mesh (``house.mesh``, built on first use). Walls are 0.1 m thick and
2.6 m high, centred on the room boundaries.

This module imports neither the generator nor the navigation grid (both read the data here):
``house.navgrid`` is attached by whoever builds the house (the generator attaches the grid it
checked the doors on).
"""

from __future__ import annotations

import dataclasses
import functools

from imaginenav_eval.sim import GENERATOR_VERSION, SCENE_DIRS, check_preset
from imaginenav_eval.sim import materials as M
from imaginenav_eval.sim import objects as O
from imaginenav_eval.sim.mesh import MeshBuilder, SceneMesh

WALL_HEIGHT = 2.6
WALL_THICKNESS = 0.1
DOOR_HEIGHT = 2.1
ARCH_HEIGHT = 2.35
ROOM_TYPES = ("living_room", "kitchen", "bedroom", "bathroom", "hallway", "office", "dining_room")
_EPS = 1e-6  # tolerance (metres) when comparing wall, door and room coordinates


@dataclasses.dataclass
class Room:
    index: int
    type: str
    rect: tuple[float, float, float, float]  # x0, y0, x1, y1 (wall centre lines)
    floor_material: str
    wall_material: str

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.rect
        return ((x0 + x1) / 2, (y0 + y1) / 2)

    def interior(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        m = WALL_THICKNESS / 2 + margin
        x0, y0, x1, y1 = self.rect
        return (x0 + m, y0 + m, x1 - m, y1 - m)


@dataclasses.dataclass
class Door:
    rooms: tuple[int, int]
    vertical: bool  # True: the wall is the line x = coord (door spans y); False: y = coord
    coord: float
    span: tuple[float, float]
    kind: str  # "door" or "archway"

    @property
    def center(self) -> tuple[float, float]:
        s = (self.span[0] + self.span[1]) / 2
        return (self.coord, s) if self.vertical else (s, self.coord)

    @property
    def height(self) -> float:
        return DOOR_HEIGHT if self.kind == "door" else ARCH_HEIGHT


@dataclasses.dataclass
class WallSegment:
    vertical: bool
    coord: float
    span: tuple[float, float]
    rooms: tuple[int | None, int | None]  # (left/below side room, right/above side room)


@dataclasses.dataclass
class ObjectInstance:
    id: int
    category: str
    room: int
    position: tuple[float, float]
    rot: int
    bbox: tuple[float, float, float, float, float]  # x0, y0, x1, y1, height (world)
    parts: list  # world-coordinate (lo, hi, material_name)
    variant: str  # material variant name for the instance's family parts
    support: int | None = None  # id of the object it stands on (tv on a cabinet)

    @property
    def category_index(self) -> int:
        return O.CATEGORY_INDEX[self.category]

    @property
    def is_goal_category(self) -> bool:
        return self.category in O.GOAL_CATEGORIES

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1, _ = self.bbox
        return ((x0 + x1) / 2, (y0 + y1) / 2)

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "category": self.category,
            "category_index": self.category_index,
            "room": self.room,
            "position": [round(self.position[0], 4), round(self.position[1], 4)],
            "rot": self.rot,
            "bbox": [round(v, 4) for v in self.bbox],
            "variant": self.variant,
            "support": self.support,
        }


@dataclasses.dataclass
class House:
    seed: int
    rooms: list[Room]
    doors: list[Door]
    walls: list[WallSegment]
    objects: list[ObjectInstance]
    bounds: tuple[float, float, float, float]
    generator_version: str = GENERATOR_VERSION
    preset: str = "standard"  # the generator preset (house_generator.PRESETS) the house was made with
    # set through the navgrid property; not part of the data (repr, ==)
    _navgrid: object = dataclasses.field(default=None, init=False, repr=False, compare=False)

    @property
    def scene_id(self) -> str:
        return scene_id_for_seed(self.seed, self.preset)

    def objects_of(self, category: str) -> list[ObjectInstance]:
        return [o for o in self.objects if o.category == category]

    def object(self, object_id: int) -> ObjectInstance:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"{self.scene_id}: no object with id {object_id}")

    def room_at(self, x: float, y: float) -> int | None:
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            if x0 <= x < x1 and y0 <= y < y1:
                return r.index
        return None

    @functools.cached_property
    def mesh(self) -> SceneMesh:
        return build_mesh(self)

    @property
    def navgrid(self):
        """The house's :class:`~imaginenav_eval.sim.navgrid.NavGrid`, attached by whoever built the
        house (:func:`~imaginenav_eval.sim.house_generator.generate_house` attaches the grid it
        checked the doors on); for a house made by hand: ``house.navgrid = NavGrid.from_house(house)``."""
        if self._navgrid is None:
            raise AttributeError(f"{self.scene_id}: no navigation grid attached "
                                 "(house.navgrid = NavGrid.from_house(house))")
        return self._navgrid

    @navgrid.setter
    def navgrid(self, grid) -> None:
        self._navgrid = grid

    def summary(self) -> dict:
        return {
            "scene_id": self.scene_id,
            "seed": self.seed,
            "preset": self.preset,
            "generator_version": self.generator_version,
            "bounds": list(self.bounds),
            "rooms": [
                {"index": r.index, "type": r.type, "rect": [round(v, 3) for v in r.rect],
                 "floor": r.floor_material, "wall": r.wall_material}
                for r in self.rooms
            ],
            "doors": [
                {"rooms": list(d.rooms), "kind": d.kind, "center": [round(v, 3) for v in d.center],
                 "width": round(d.span[1] - d.span[0], 3)}
                for d in self.doors
            ],
            "objects": [o.to_dict() for o in self.objects],
        }


def scene_id_for_seed(seed: int, preset: str = "standard") -> str:
    """``grid/house_NNNNNN.glb`` (standard preset), ``grid-large/house_NNNNNN.glb`` (large)."""
    return f"{SCENE_DIRS[check_preset(preset)]}/house_{int(seed):06d}.glb"


def parse_scene_id(scene_id: str) -> tuple[str, int]:
    """(preset, seed) of a scene id, the inverse of :func:`scene_id_for_seed`; raises ValueError on
    anything else. The folder just above ``house_NNNNNN`` names the preset (``grid-large``: large);
    any other folder, or none, is the standard preset, as before presets existed."""
    import re

    m = re.fullmatch(r"(?:(?:.*/)?([^/]*)/)?house_(\d+)(?:\.glb)?", str(scene_id))
    if not m:
        raise ValueError(f"scene_id {scene_id!r} is not a grid house (expected 'grid/house_NNNNNN.glb' "
                         "or 'grid-large/house_NNNNNN.glb')")
    folder = m.group(1)
    preset = next((p for p, d in SCENE_DIRS.items() if d == folder and p != "standard"), "standard")
    return preset, int(m.group(2))


def seed_from_scene_id(scene_id: str) -> int:
    """The house seed of a scene id (:func:`parse_scene_id` gives the preset too)."""
    return parse_scene_id(scene_id)[1]


def preset_from_scene_id(scene_id: str) -> str:
    return parse_scene_id(scene_id)[0]


def wall_pieces(house: House):
    """Solid wall boxes ``(x0, y0, z0, x1, y1, z1, segment)`` after cutting the door openings."""
    t = WALL_THICKNESS / 2
    out = []
    for seg in house.walls:
        openings = []
        for d in house.doors:
            if (d.vertical == seg.vertical and abs(d.coord - seg.coord) < _EPS
                    and d.span[0] < seg.span[1] and d.span[1] > seg.span[0]):
                openings.append((max(d.span[0], seg.span[0]), min(d.span[1], seg.span[1]), d.height))
        openings.sort()
        cur = seg.span[0]
        pieces = []
        for a, b, h in openings:
            if a > cur:
                pieces.append((cur, a, 0.0, WALL_HEIGHT))
            pieces.append((a, b, h, WALL_HEIGHT))
            cur = b
        if cur < seg.span[1]:
            pieces.append((cur, seg.span[1], 0.0, WALL_HEIGHT))
        for a, b, z0, z1 in pieces:
            if seg.vertical:
                out.append((seg.coord - t, a, z0, seg.coord + t, b, z1, seg))
            else:
                out.append((a, seg.coord - t, z0, b, seg.coord + t, z1, seg))
    return out


def build_mesh(house: House) -> SceneMesh:
    mb = MeshBuilder()
    idx = M.MATERIAL_INDEX
    rooms = house.rooms
    for x0, y0, z0, x1, y1, z1, seg in wall_pieces(house):
        left, right = seg.rooms
        mat_l = idx[rooms[left].wall_material] if left is not None else None
        mat_r = idx[rooms[right].wall_material] if right is not None else None
        neg, pos = ("-x", "+x") if seg.vertical else ("-y", "+y")
        ends = ("-y", "+y") if seg.vertical else ("-x", "+x")
        if mat_l is not None:
            mb.add_box((x0, y0, z0), (x1, y1, z1), mat_l, faces=(neg,))
        if mat_r is not None:
            mb.add_box((x0, y0, z0), (x1, y1, z1), mat_r, faces=(pos,))
        jamb = mat_l if mat_l is not None else mat_r
        mb.add_box((x0, y0, z0), (x1, y1, z1), jamb, faces=ends + (("-z",) if z0 > 0 else ()))
    for o in house.objects:
        for lo, hi, mat in o.parts:
            faces = ("-x", "+x", "-y", "+y", "+z") if lo[2] <= 1e-6 else ("-x", "+x", "-y", "+y", "+z", "-z")
            mb.add_box(lo, hi, idx[mat], instance=o.id, faces=faces, tile=0.5)
    # floors and ceilings last: the renderer can draw them after everything else
    for r in rooms:
        x0, y0, x1, y1 = r.rect
        mb.add_box((x0, y0, -0.01), (x1, y1, 0.0), idx[r.floor_material], faces=("+z",))
        mb.add_box((x0, y0, WALL_HEIGHT), (x1, y1, WALL_HEIGHT + 0.01), idx["ceiling"], faces=("-z",), tile=2.0)
    instances = [{"id": 0, "category": "background", "category_index": 0}]
    instances += [{"id": o.id, "category": o.category, "category_index": o.category_index} for o in house.objects]
    return mb.build(M.texture_stack(), M.MATERIAL_NAMES, instances)
