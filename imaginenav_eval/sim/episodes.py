"""Navigation episodes: generation, and files modelled on Habitat's ObjectNav-v1 JSON.

A file is ``{"episodes": [...], "generator_version": ..., "split": ...}`` (``.json`` or
``.json.gz``). Each episode has Habitat's fields — ``episode_id``, ``scene_id``,
``start_position`` ``[x, y, z]`` (y up, Habitat frame), ``start_rotation`` ``[x, y, z, w]``,
``object_category``, ``goals`` (one per goal instance: ``object_id``, ``object_category``,
``position``, ``view_points`` as ``{"agent_state": {"position", "rotation"}}``) and
``info.geodesic_distance`` / ``info.euclidean_distance`` — plus ``task`` (``objectnav``,
``insinav`` or ``pointnav``), ``goal_object_id`` and ``goal_image`` (camera pose of the
instance's goal image) for InsINav, and ``goal_position`` for PointNav.

The view points in a file are subsampled to a 0.25 m lattice to keep files small; the simulator
measures distances to the full 5 cm view-point set of the goal objects, recomputed from the scene.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_data.poses import floor_to_habitat, habitat_to_floor
from imaginenav_eval.sim import CAMERA_HEIGHT, GENERATOR_VERSION, GENERATOR_VERSIONS, HFOV_DEG, generator_version
from imaginenav_eval.sim.house import House, parse_scene_id, scene_id_for_seed, seed_from_scene_id
from imaginenav_eval.sim.objects import CATEGORY_INDEX, GOAL_CATEGORIES

TASKS = ("objectnav", "insinav", "pointnav")


@dataclasses.dataclass
class NavEpisode:
    episode_id: str
    scene_id: str
    task: str
    start_pose: tuple[float, float, float]  # floor frame (x, y, yaw)
    object_category: str | None
    goal_object_ids: list[int]
    geodesic_distance: float
    euclidean_distance: float
    goal_object_id: int | None = None  # InsINav: the one instance to find
    goal_image_pose: tuple[float, float, float] | None = None  # InsINav goal image camera
    goal_position: tuple[float, float] | None = None  # PointNav

    @property
    def seed(self) -> int:
        return seed_from_scene_id(self.scene_id)

    @property
    def preset(self) -> str:
        """The house preset of the scene (``grid-large/...``: large)."""
        return parse_scene_id(self.scene_id)[0]

    # ------------------------------------------------------------------ JSON
    def to_json(self, house: House | None = None) -> dict:
        pos, rot = floor_to_habitat(self.start_pose)
        d = {
            "episode_id": self.episode_id,
            "scene_id": self.scene_id,
            "task": self.task,
            "start_position": _r(pos),
            "start_rotation": _r(rot),
            "object_category": self.object_category,
            "goals": [],
            "info": {
                "geodesic_distance": round(self.geodesic_distance, 4),
                "euclidean_distance": round(self.euclidean_distance, 4),
            },
        }
        if house is not None and self.task != "pointnav":
            d["goals"] = [_goal_json(house, house.object(i)) for i in self.goal_object_ids]
        else:
            d["goals"] = [{"object_id": i, "object_category": self.object_category} for i in self.goal_object_ids]
        if self.task == "insinav":
            gpos, grot = floor_to_habitat(self.goal_image_pose, height=CAMERA_HEIGHT)
            d["goal_object_id"] = self.goal_object_id
            d["goal_image"] = {"position": _r(gpos), "rotation": _r(grot), "hfov": HFOV_DEG}
        if self.task == "pointnav":
            gp, _ = floor_to_habitat((*self.goal_position, 0.0))
            d["goal_position"] = _r(gp)
            d["goals"] = [{"position": _r(gp), "radius": None}]
        return d

    @classmethod
    def from_json(cls, d: dict, where: str) -> "NavEpisode":
        def need(key, kind=None):
            if key not in d:
                raise UserError(f"{where}: missing field '{key}'")
            v = d[key]
            if kind is not None and not isinstance(v, kind):
                raise UserError(f"{where}: field '{key}' must be {getattr(kind, '__name__', kind)}, "
                                f"got {type(v).__name__}")
            return v

        def vec(key, n, src=None, label=None):
            v = (src if src is not None else d).get(key)
            label = label or key
            if v is None:
                raise UserError(f"{where}: missing field '{label}'")
            if (not isinstance(v, list) or len(v) != n
                    or not all(_is_number(a) and math.isfinite(a) for a in v)):
                raise UserError(f"{where}: field '{label}' must be {n} finite numbers, got {v!r}")
            return v

        def rotation(key, src=None, label=None):
            q = vec(key, 4, src, label)
            label = label or key
            if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                raise UserError(f"{where}: field '{label}' is not a unit quaternion: {q!r}")
            if abs(q[0]) > 1e-2 or abs(q[2]) > 1e-2:
                raise UserError(f"{where}: field '{label}' tilts the agent ({q!r}); only rotations about "
                                "the vertical y axis [0, y, 0, w] are valid")
            return q

        eid = str(need("episode_id"))
        scene = need("scene_id", str)
        try:
            seed_from_scene_id(scene)
        except ValueError as exc:
            raise UserError(f"{where}: field 'scene_id': {exc}") from None
        task = d.get("task", "objectnav")
        if task not in TASKS:
            raise UserError(f"{where}: field 'task' must be one of {TASKS}, got {task!r}")
        pos = vec("start_position", 3)
        rot = rotation("start_rotation")
        start = tuple(float(v) for v in habitat_to_floor(pos, rot))
        info = need("info", dict)
        geo = info.get("geodesic_distance")
        if not _is_number(geo) or not math.isfinite(geo) or geo < 0:
            raise UserError(f"{where}: field 'info.geodesic_distance' must be a finite number >= 0, got {geo!r}")
        euc = info.get("euclidean_distance", math.nan)
        if not _is_number(euc):
            raise UserError(f"{where}: field 'info.euclidean_distance' must be a number, got {euc!r}")
        cat = d.get("object_category")
        if task != "pointnav" and cat not in CATEGORY_INDEX:
            raise UserError(f"{where}: field 'object_category' {cat!r} is not a known category")
        goals = need("goals", list)
        ids = []
        for k, g in enumerate(goals):
            if task == "pointnav":
                break
            if (not isinstance(g, dict) or not isinstance(g.get("object_id"), int)
                    or isinstance(g.get("object_id"), bool)):
                raise UserError(f"{where}: field 'goals[{k}].object_id' must be an integer")
            ids.append(int(g["object_id"]))
        if task != "pointnav" and not ids:
            raise UserError(f"{where}: field 'goals' is empty")
        ep = cls(eid, scene, task, start, cat, ids, float(geo), float(euc))
        if task == "insinav":
            gid = need("goal_object_id", int)
            if isinstance(gid, bool) or gid not in ids:
                raise UserError(f"{where}: field 'goal_object_id' {gid!r} is not one of the goals' object ids {ids}")
            ep.goal_object_id = int(gid)
            gi = need("goal_image", dict)
            gpos = vec("position", 3, gi, "goal_image.position")
            grot = rotation("rotation", gi, "goal_image.rotation")
            ep.goal_image_pose = tuple(float(v) for v in habitat_to_floor(gpos, grot))
        if task == "pointnav":
            gp = vec("goal_position", 3)
            ep.goal_position = (float(gp[0]), float(-gp[2]))
        return ep


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _r(v, nd=4):
    return [round(float(a), nd) for a in np.asarray(v).ravel()]


def _goal_json(house: House, obj) -> dict:
    grid = house.navgrid
    mask = object_view_points(house, obj.id)
    rr, cc = np.nonzero(mask)
    x, y = grid.cell_center(rr, cc)
    # subsample to a 0.25 m lattice
    key = np.stack([np.floor(x / 0.25), np.floor(y / 0.25)], 1)
    _, first = np.unique(key, axis=0, return_index=True)
    vps = []
    for k in np.sort(first):
        yaw = math.atan2(obj.center[1] - y[k], obj.center[0] - x[k])
        p, q = floor_to_habitat((x[k], y[k], yaw))
        vps.append({"agent_state": {"position": _r(p, 3), "rotation": _r(q)}})
    cx, cy = obj.center
    p, _ = floor_to_habitat((cx, cy, 0.0), height=obj.bbox[4] / 2)
    return {"object_id": obj.id, "object_category": obj.category, "position": _r(p, 3),
            "room": house.rooms[obj.room].type, "view_points": vps}


# ------------------------------------------------------------------ distance fields


def object_view_points(house: House, object_id: int) -> np.ndarray:
    grid = house.navgrid
    key = ("viewpoints", object_id)
    m = grid._fields.get(key)
    if m is None:
        obj = house.object(object_id)
        m = grid.view_point_mask(obj.bbox)
        grid._fields[key] = m
    return m


def objects_distance_field(house: House, object_ids) -> np.ndarray:
    """Geodesic distance (m) from every cell to the nearest view point of any of ``object_ids``."""
    grid = house.navgrid
    ids = tuple(sorted(int(i) for i in object_ids))
    key = ("goal", ids)
    f = grid._fields.get(key)
    if f is None:
        mask = np.zeros(grid.shape, bool)
        for i in ids:
            mask |= object_view_points(house, i)
        f = grid.distance_field(mask)
        f.setflags(write=False)
        grid._fields[key] = f
    return f


def goal_distance_field(house: House, episode: NavEpisode) -> np.ndarray:
    """Geodesic distance (m) from every cell to the episode's goal (view points or point)."""
    if episode.task == "pointnav":
        return house.navgrid.point_field(*episode.goal_position)
    ids = (episode.goal_object_id,) if episode.task == "insinav" else episode.goal_object_ids
    return objects_distance_field(house, ids)


def goal_reachable(house: House, episode: NavEpisode, x: float, y: float) -> bool:
    """Whether :func:`goal_distance_field` is finite at (x, y), without computing the field: a
    distance field is finite exactly on the regions (connected navigable cells) holding its
    sources, so this compares region labels instead of running the fast marching method."""
    grid = house.navgrid
    if episode.task == "pointnav":
        r, c = grid._snap(*episode.goal_position)  # the source cell of point_field
        sources = np.zeros(grid.shape, bool)
        sources[r, c] = True
    else:
        ids = (episode.goal_object_id,) if episode.task == "insinav" else episode.goal_object_ids
        sources = np.zeros(grid.shape, bool)
        for i in ids:
            sources |= object_view_points(house, int(i))
        sources &= grid.navigable
    r, c = grid.to_cell(x, y)
    if not (grid.in_bounds(r, c) and grid.navigable[r, c]):
        return False
    return bool(sources.any()) and int(grid.component[r, c]) in set(np.unique(grid.component[sources]).tolist())


# ------------------------------------------------------------------ generation


@dataclasses.dataclass
class EpisodeRules:
    min_geodesic: float = 1.0
    max_geodesic: float = 30.0
    min_ratio: float = 1.1  # geodesic / euclidean
    keep_easy_probability: float = 0.1  # episodes below min_ratio are kept with this probability
    same_room_keep_probability: float = 0.3  # goal in the start's room: kept with this probability
    point_min: float = 1.0
    point_max: float = 8.0
    max_tries: int = 400


def _goal_categories(house: House):
    cats = []
    for c in GOAL_CATEGORIES:
        objs = house.objects_of(c)
        if any(object_view_points(house, o.id)[house.navgrid.main_region()].any() for o in objs):
            cats.append(c)
    return cats


def generate_episodes(house: House, n: int, seed: int, task: str = "objectnav", rules: EpisodeRules | None = None,
                      id_prefix: str = "") -> list[NavEpisode]:
    """Up to ``n`` solvable episodes in ``house`` (fewer if the house cannot hold them)."""
    if task not in TASKS:
        raise UserError(f"unknown task {task!r}; choose one of {TASKS}")
    rules = rules or EpisodeRules()
    rng = np.random.default_rng([int(seed), house.seed, TASKS.index(task)])
    grid = house.navgrid
    main = grid.main_region()
    out: list[NavEpisode] = []
    if task == "objectnav":
        cats = _goal_categories(house)
        if not cats:
            return out
        order = [cats[i % len(cats)] for i in rng.permutation(max(n, len(cats)))][:n]
        targets = [("cat", c) for c in order]
    elif task == "insinav":
        multi = [o for o in house.objects if o.is_goal_category and len(house.objects_of(o.category)) >= 2
                 and object_view_points(house, o.id)[main].any()]
        if not multi:
            return out
        targets = [("inst", multi[int(i) % len(multi)].id) for i in rng.permutation(max(n, len(multi)))[:n]]
    else:
        targets = [("point", None)] * n
    for k, (kind, target) in enumerate(targets):
        ep = None
        for _ in range(rules.max_tries):
            sx, sy = grid.sample_navigable(rng, 1)[0]  # the main region
            yaw = float(rng.uniform(-math.pi, math.pi))
            if kind == "point":
                gx, gy = grid.sample_navigable(rng, 1)[0]  # the main region
                geo = grid.geodesic_distance((sx, sy), (gx, gy))
                euc = math.hypot(gx - sx, gy - sy)
                if not (rules.point_min <= geo <= rules.point_max):
                    continue
                if geo / max(euc, 1e-6) < rules.min_ratio and rng.random() > rules.keep_easy_probability:
                    continue
                ep = NavEpisode("", house.scene_id, "pointnav", (sx, sy, yaw), None, [], geo, euc,
                                goal_position=(float(gx), float(gy)))
                break
            if kind == "cat":
                ids = [o.id for o in house.objects_of(target)]
                probe = NavEpisode("", house.scene_id, "objectnav", (sx, sy, yaw), target, ids, 0.0, 0.0)
            else:
                obj = house.object(target)
                ids = [o.id for o in house.objects_of(obj.category)]
                probe = NavEpisode("", house.scene_id, "insinav", (sx, sy, yaw), obj.category, ids, 0.0, 0.0,
                                   goal_object_id=obj.id)
            field = goal_distance_field(house, probe)
            geo = grid.lookup(field, sx, sy)
            if not (rules.min_geodesic <= geo <= rules.max_geodesic):
                continue
            vp = np.zeros(grid.shape, bool)
            for i in ([probe.goal_object_id] if kind == "inst" else ids):
                vp |= object_view_points(house, i)
            rr, cc = np.nonzero(vp)
            vx, vy = grid.cell_center(rr, cc)
            euc = float(np.min(np.hypot(vx - sx, vy - sy)))
            if geo / max(euc, 1e-6) < rules.min_ratio and rng.random() > rules.keep_easy_probability:
                continue
            start_room = house.room_at(sx, sy)
            goal_rooms = {house.object(i).room for i in ([probe.goal_object_id] if kind == "inst" else ids)}
            if start_room in goal_rooms and rng.random() > rules.same_room_keep_probability:
                continue
            probe.geodesic_distance, probe.euclidean_distance = float(geo), euc
            if kind == "inst":
                probe.goal_image_pose = _goal_image_pose(house, probe.goal_object_id, rng)
            ep = probe
            break
        if ep is not None:
            tag = "" if house.preset == "standard" else f"{house.preset}-"  # ids stay unique across presets
            ep.episode_id = f"{id_prefix}{tag}{house.seed}-{task}-{k}"
            out.append(ep)
    return out


def _goal_image_pose(house: House, object_id: int, rng):
    """A camera pose looking at the instance from one of its view points.

    Chosen geometrically (no rendering, so episode files do not depend on the renderer): among
    the view points 0.8-1.6 m from the object's centre, those whose line of sight to the centre
    crosses no other furniture, then one at random.
    """
    grid = house.navgrid
    obj = house.object(object_id)
    mask = object_view_points(house, object_id) & grid.main_region()
    rr, cc = np.nonzero(mask)
    x, y = grid.cell_center(rr, cc)
    cx, cy = obj.center
    dist = np.hypot(x - cx, y - cy)
    half = 0.5 * max(obj.bbox[2] - obj.bbox[0], obj.bbox[3] - obj.bbox[1])
    good = (dist >= 0.8 + half * 0.5) & (dist <= 1.6 + half)
    idx = np.nonzero(good)[0] if good.any() else np.argsort(-dist)[:10]
    others = np.zeros(grid.shape, bool)
    for o in house.objects:
        if o.id != object_id and o.id != obj.support and o.support != object_id:
            x0, y0, x1, y1, _ = o.bbox
            r0, c0 = grid.to_cell(x0, y0)
            r1, c1 = grid.to_cell(x1, y1)
            others[max(int(r0), 0):int(r1) + 1, max(int(c0), 0):int(c1) + 1] = True
    # walls grown by 15 cm, so the view does not graze a door jamb; checked over the first 80 %
    # of the ray (objects stand against walls)
    from scipy import ndimage

    near_wall = ndimage.binary_dilation(grid.walls, iterations=3)
    steps = 40
    hit = grid.segment_hits(x[idx], y[idx], np.full(len(idx), cx), np.full(len(idx), cy), others | grid.walls, steps)
    graze = grid.segment_hits(x[idx], y[idx], np.full(len(idx), cx), np.full(len(idx), cy), near_wall, steps)
    hit |= graze & (np.linspace(0.0, 1.0, steps)[None, :] < 0.8)
    clear = idx[~hit.any(axis=1)]
    pool = clear if len(clear) else idx
    k = int(pool[int(rng.integers(len(pool)))])
    return (float(x[k]), float(y[k]), math.atan2(cy - y[k], cx - x[k]))


# ------------------------------------------------------------------ files


def save_episodes(path, episodes: list[NavEpisode], houses: dict[int, House] | None = None, **header) -> Path:
    from imaginenav_data.cards import atomic_output_file

    path = Path(path)
    houses = houses or {}
    body = {
        "generator_version": episodes_generator_version(episodes),
        **header,
        "category_to_task_category_id": {c: i for i, c in enumerate(GOAL_CATEGORIES)},
        "episodes": [e.to_json(_house_of(houses, e)) for e in episodes],
    }
    data = json.dumps(body, separators=(",", ":")).encode()
    with atomic_output_file(path) as tmp:
        if path.name.endswith(".gz"):
            # the header names the file (not the temporary one, whose name is random): same bytes each run
            with open(tmp, "wb") as fh, gzip.GzipFile(path.name[:-3], "wb", fileobj=fh, mtime=0) as gz:
                gz.write(data)
        else:
            tmp.write_bytes(data)
    return path


def _house_of(houses: dict, e: NavEpisode) -> House | None:
    """The episode's house in ``houses`` (keyed by seed, as generate_split_episodes gives them)."""
    h = houses.get(e.seed)
    if h is not None and h.scene_id != e.scene_id:
        raise ValueError(f"episode {e.episode_id} is in {e.scene_id}, but houses[{e.seed}] is {h.scene_id}")
    return h


def load_episodes(path, check_version: bool = True) -> list[NavEpisode]:
    """Read an episode file; any problem raises UserError naming the file, episode and field."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such episode file")
    try:
        raw = path.read_bytes()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        body = json.loads(raw)
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not a readable episode JSON file ({exc})") from None
    if not isinstance(body, dict) or not isinstance(body.get("episodes"), list):
        raise UserError(f"{path}: missing field 'episodes' (a list)")
    version = body.get("generator_version")
    known = set(GENERATOR_VERSIONS.values())
    if check_version and version is not None and not (isinstance(version, str) and set(version.split("+")) <= known):
        raise UserError(
            f"{path}: field 'generator_version' is {version!r} but this simulator is {GENERATOR_VERSION!r} "
            f"({', '.join(f'{v} for {p} houses' for p, v in GENERATOR_VERSIONS.items() if p != 'standard')}); "
            "regenerate the episodes with `imaginenav sim episodes`"
        )
    eps = []
    for i, d in enumerate(body["episodes"]):
        eid = d.get("episode_id", "?") if isinstance(d, dict) else "?"
        where = f"{path}: episode {i} ({eid})"
        if not isinstance(d, dict):
            raise UserError(f"{where}: not a JSON object")
        eps.append(NavEpisode.from_json(d, where))
    if check_version and version is not None:
        want = set(version.split("+"))
        for i, e in enumerate(eps):
            if generator_version(e.preset) not in want:
                raise UserError(f"{path}: episode {i} ({e.episode_id}): field 'scene_id' {e.scene_id!r} is a "
                                f"{e.preset} house but the file's 'generator_version' is {version!r}")
    return eps


def episodes_generator_version(episodes) -> str:
    """The generator version an episode file records: its houses' preset's (``a+b`` when the
    file mixes presets; a file with no episodes records the standard one)."""
    versions = sorted({generator_version(e.preset) for e in episodes}) or [GENERATOR_VERSION]
    return "+".join(versions)


def check_episode_in_house(ep: NavEpisode, house: House, where: str = "") -> None:
    """Raise UserError if the episode's start or goals do not fit the regenerated house."""
    x0, y0, x1, y1 = house.bounds
    sx, sy, _ = ep.start_pose
    tag = f"{where}episode {ep.episode_id}: "
    if not (x0 <= sx <= x1 and y0 <= sy <= y1):
        raise UserError(f"{tag}field 'start_position' ({sx:.2f}, {sy:.2f}) lies outside {house.scene_id}'s bounds")
    grid = house.navgrid
    if not grid.is_navigable(sx, sy):
        raise UserError(f"{tag}field 'start_position' ({sx:.2f}, {sy:.2f}) is not navigable in {house.scene_id} "
                        "(inside a wall or furniture)")
    ids = {o.id for o in house.objects}
    for i in ep.goal_object_ids + ([ep.goal_object_id] if ep.goal_object_id is not None else []):
        if i not in ids:
            raise UserError(f"{tag}goal object {i} does not exist in {house.scene_id}")
    if ep.task == "pointnav":
        gx, gy = ep.goal_position
        if not (x0 <= gx <= x1 and y0 <= gy <= y1):
            raise UserError(f"{tag}field 'goal_position' lies outside {house.scene_id}'s bounds")
    if not goal_reachable(house, ep, sx, sy):
        raise UserError(f"{tag}the goal cannot be reached from 'start_position' in {house.scene_id}")


__all__ = [
    "NavEpisode",
    "EpisodeRules",
    "generate_episodes",
    "save_episodes",
    "load_episodes",
    "goal_distance_field",
    "goal_reachable",
    "objects_distance_field",
    "object_view_points",
    "scene_id_for_seed",
]


def generate_split_episodes(seeds, episodes_per_scene: dict[str, int], episode_seed: int, tasks=None,
                            progress: bool = True, preset: str = "standard"
                            ) -> tuple[list[NavEpisode], dict[int, House], dict]:
    """Episodes for many houses of one preset; returns (episodes, houses by seed, per-task counts)."""
    from tqdm import tqdm

    from imaginenav_eval.sim.house_generator import generate_house

    tasks = [t for t in episodes_per_scene if (tasks is None or t in tasks)]
    episodes: list[NavEpisode] = []
    houses: dict[int, House] = {}
    counts = {t: 0 for t in tasks}
    for seed in tqdm(list(seeds), desc="episodes", unit="house", disable=not progress):
        house = generate_house(seed, preset)
        houses[seed] = house
        for t in tasks:
            eps = generate_episodes(house, episodes_per_scene[t], seed=episode_seed, task=t)
            counts[t] += len(eps)
            episodes.extend(eps)
    return episodes, houses, counts


def write_goal_images(episodes, houses: dict, out, size: int = 256, overwrite: bool = False) -> int:
    """Render each InsINav episode's goal image to ``out/<episode_id>.png``; returns the count."""
    import cv2

    from imaginenav_data.cards import atomic_output_dir
    from imaginenav_eval.sim.renderer import Renderer

    ins = [e for e in episodes if e.task == "insinav"]
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        by_house: dict[int, list] = {}
        for e in ins:
            by_house.setdefault(e.seed, []).append(e)
        for seed, eps in by_house.items():
            with Renderer(houses[seed].mesh, width=size, height=size) as r:
                for e in eps:
                    rgb = r.render(*e.goal_image_pose, pitch=0.0, outputs=("rgb",))["rgb"]
                    cv2.imwrite(str(Path(tmp) / f"{e.episode_id}.png"), rgb[..., ::-1])
    return len(ins)
