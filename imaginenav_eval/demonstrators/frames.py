"""``imaginenav collect-frames``: labelled frames (RGB, depth, class and instance maps) from the simulator.

Each house of the split gives ``frames_per_house`` frames (the last house used gives the rest), of
three sources, in this order within the house:

* ``random`` — a random navigable point of the house's main region, a uniform heading and a pitch
  drawn from :data:`PITCHES` (mostly level, as the agent looks; sometimes 30° down or up);
* ``demo`` — poses along one human-like ObjectNav demonstration in the house (the
  :class:`~imaginenav_eval.demonstrators.human_like.HumanLikeDemonstrator`, at most
  ``demo_max_steps`` steps), picked at random steps of its path: what an agent exploring the house
  sees (doorways, corridors, objects approached);
* ``warp`` — the view the offline planner scores: a level 6-view panorama at a random navigable
  point is forward-warped (:class:`~imaginenav_eval.agent.nvs.WarpNVS`) to a waypoint of one view,
  drawn around Where2Imagine's predictions (0.75-3 m ahead, up to 0.75 m aside, a turn of 0 or ±30°)
  and pulled back from obstacles like every imagined waypoint; the label map is warped with the same
  winners, and its holes are ``IGNORE_INDEX`` (the RGB shows them magenta, as the planner sees them).

Labels (:data:`~imaginenav_eval.sim.objects.PERCEPTION_CLASSES`): the simulator's category index
for object pixels; structure pixels (instance 0) become floor, wall or ceiling by the height of the
surface they see, computed from the unclipped depth and the camera pitch (floor below 5 cm, ceiling
within 5 cm of the wall height, wall in between) — exact for this mesh, where floors and ceilings
are the only horizontal structure. Pixels that see nothing stay "background".

Every house is seeded on its own (``[seed, house seed]``), so the frames do not depend on ``-j``.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.sim import CAMERA_HEIGHT, DEPTH_RANGE, HFOV_DEG

# (pitch in degrees, probability) of random frames
PITCHES = ((0.0, 0.7), (-30.0, 0.2), (30.0, 0.1))
FLOOR_TOLERANCE = 0.05  # metres: a structure point this near the floor / ceiling plane is floor / ceiling
RENDER_OUTPUTS = ("rgb", "depth", "raw_depth", "semantic", "instance")


@dataclasses.dataclass
class FrameOptions:
    frames: int = 1000
    frames_per_house: int = 25
    size: int = 128
    warp_fraction: float = 0.2
    demo_fraction: float = 0.4
    seed: int = 0
    demo_max_steps: int = 300

    def validate(self) -> None:
        if self.frames < 1:
            raise UserError(f"-n {self.frames}: must be at least 1")
        if self.frames_per_house < 1:
            raise UserError(f"--frames-per-house {self.frames_per_house}: must be at least 1")
        if not 16 <= self.size <= 1024:
            raise UserError(f"--size {self.size}: choose 16..1024 pixels")
        for name, v in (("--warp-fraction", self.warp_fraction), ("--demo-fraction", self.demo_fraction)):
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise UserError(f"{name} {v}: must be in [0, 1]")
        if self.warp_fraction + self.demo_fraction > 1.0 + 1e-9:
            raise UserError(f"--warp-fraction {self.warp_fraction} + --demo-fraction {self.demo_fraction}: "
                            "must add up to at most 1 (the rest are random poses)")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: seeds are non-negative integers")
        if self.demo_max_steps < 2:
            raise UserError(f"--demo-max-steps {self.demo_max_steps}: must be at least 2")

    def quotas(self, count: int) -> dict:
        """Frames of each source for a house giving ``count`` frames."""
        n_warp = int(round(count * self.warp_fraction))
        n_demo = min(count - n_warp, int(round(count * self.demo_fraction)))
        return {"random": count - n_warp - n_demo, "demo": n_demo, "warp": n_warp}


def house_units(house_seeds, cfg: FrameOptions) -> list[tuple[int, int]]:
    """``(house seed, frames)`` in split order until ``cfg.frames`` are covered."""
    units, left = [], cfg.frames
    for s in house_seeds:
        if left <= 0:
            break
        k = min(cfg.frames_per_house, left)
        units.append((int(s), k))
        left -= k
    if left > 0:
        n = len(units)
        raise UserError(f"-n {cfg.frames}: {n} house{'s' if n != 1 else ''} x --frames-per-house "
                        f"{cfg.frames_per_house} give only {cfg.frames - left} frames (give more houses or frames per "
                        "house)")
    return units


# ------------------------------------------------------------------------------ labels


def structure_labels(semantic, instance, raw_depth, pitch: float, intr) -> np.ndarray:
    """uint8 (…, H, W) perception labels of rendered views (see the module docstring)."""
    from imaginenav_eval.sim.house import WALL_HEIGHT
    from imaginenav_eval.sim.objects import CATEGORIES

    floor, wall, ceiling = len(CATEGORIES), len(CATEGORIES) + 1, len(CATEGORIES) + 2
    sem = np.asarray(semantic)
    z = np.asarray(raw_depth, np.float64)
    h = sem.shape[-2]
    t_up = -((np.arange(h, dtype=np.float64) + 0.5 - intr.cy) / intr.fy)[:, None]  # per row
    hit = np.isfinite(z)
    height = intr.camera_height + np.where(hit, z, 0.0) * (math.sin(pitch) + t_up * math.cos(pitch))
    lab = sem.astype(np.uint8).copy()
    structure = (np.asarray(instance) == 0) & hit
    lab[structure] = wall
    lab[structure & (height < FLOOR_TOLERANCE)] = floor
    lab[structure & (height > WALL_HEIGHT - FLOOR_TOLERANCE)] = ceiling
    return lab


# ------------------------------------------------------------------------------ recording one house


class FrameRecorder:
    """Records the frames of one house after another (one simulator, renderer and warp NVS)."""

    def __init__(self, cfg: FrameOptions):
        import os

        os.environ.setdefault("LP_NUM_THREADS", "0")
        from imaginenav_eval.agent.nvs import WarpNVS
        from imaginenav_eval.agent.types import Intrinsics
        from imaginenav_eval.demonstrators.human_like import HumanLikeDemonstrator
        from imaginenav_eval.sim.env import NavEnv

        self.cfg = cfg
        self.env = NavEnv(width=cfg.size, height=cfg.size, max_steps=cfg.demo_max_steps,
                          outputs=("rgb", "depth", "semantic"))
        self.demo = HumanLikeDemonstrator()
        self.nvs = WarpNVS()
        self.intr = Intrinsics(width=cfg.size, height=cfg.size, hfov_deg=HFOV_DEG, camera_height=CAMERA_HEIGHT,
                               depth_range=DEPTH_RANGE)

    def close(self) -> None:
        self.env.close()

    def _render(self, pose, pitch: float) -> dict:
        v = self.env.renderer.render(pose[0], pose[1], pose[2], pitch=pitch, outputs=RENDER_OUTPUTS)
        return {"rgb": v["rgb"], "depth": v["depth"], "instance": v["instance"],
                "label": structure_labels(v["semantic"], v["instance"], v["raw_depth"], pitch, self.intr)}

    def _random_pose(self, rng) -> np.ndarray:
        x, y = self.env.house.navgrid.sample_navigable(rng, 1)[0]
        return np.array([x, y, rng.uniform(-math.pi, math.pi)])

    def _demo_poses(self, house, n: int, rng) -> list:
        """Up to ``n`` (pose, pitch) at random steps of one human-like demonstration in the house."""
        from imaginenav_eval.sim.episodes import generate_episodes

        if n <= 0:
            return []
        eps = generate_episodes(house, 1, seed=self.cfg.seed, task="objectnav")
        if not eps:
            return []
        res = self.demo.run(self.env, eps[0], np.random.default_rng([self.cfg.seed, house.seed, 0xDE30]))
        path = [(np.asarray(f["pose"], np.float64).copy(), float(f["pitch"])) for f in res["frames"]]
        pick = np.sort(rng.choice(len(path), size=min(n, len(path)), replace=False))
        return [path[int(i)] for i in pick]

    def _warp_frame(self, rng) -> dict:
        from imaginenav_data.frames import IGNORE_INDEX
        from imaginenav_eval.agent.imagination import Imagination

        pose = self._random_pose(rng)
        pano = self.env.renderer.render_panorama(pose[0], pose[1], pose[2], pitch=0.0, outputs=RENDER_OUTPUTS)
        label = structure_labels(pano["semantic"], pano["instance"], pano["raw_depth"], 0.0, self.intr)
        views = {"rgb": pano["rgb"], "depth": pano["depth"], "semantic": label.astype(np.int32),
                 "instance": pano["instance"]}
        raw = np.stack([rng.uniform(-0.75, 0.75, 6), rng.uniform(0.75, 3.0, 6),
                        np.radians(rng.choice([-30.0, 0.0, 30.0], 6))], axis=1)

        class _Drawn(Imagination):
            name = "frames-random"

            def raw_proposals(self, pano, intr):
                return raw

        options = _Drawn().propose(views, pose, self.intr)
        opt = options[int(rng.integers(6))]
        self.nvs.fill([opt], views, pose, self.intr)
        sem = np.asarray(opt.semantic)
        return {"rgb": opt.rgb, "depth": opt.depth, "instance": opt.instance,
                "label": np.where(sem < 0, IGNORE_INDEX, sem).astype(np.uint8), "pose": np.asarray(opt.pose),
                "pitch": 0.0}

    def record_house(self, house_seed: int, count: int) -> list[dict]:
        """``count`` frames of one house: dicts with scene_id, source, pose, pitch, rgb, depth, label, instance."""
        cfg = self.cfg
        house = self.env.load_house(house_seed)
        rng = np.random.default_rng([cfg.seed, int(house_seed), 0xF4A3])
        q = cfg.quotas(count)
        demo = self._demo_poses(house, q["demo"], rng)
        self.env.load_house(house_seed)  # the demonstrator's reset loads it again; keep it explicit
        q["random"] += q["demo"] - len(demo)  # a short or impossible demonstration: random poses instead
        frames = []
        for _ in range(q["random"]):
            pose = self._random_pose(rng)
            (deg,) = rng.choice([p for p, _ in PITCHES], 1, p=[w for _, w in PITCHES])
            pitch = math.radians(float(deg))
            frames.append({"source": "random", "pose": pose, "pitch": pitch, **self._render(pose, pitch)})
        for pose, pitch in demo:
            frames.append({"source": "demo", "pose": pose, "pitch": pitch, **self._render(pose, pitch)})
        for _ in range(q["warp"]):
            frames.append({"source": "warp", **self._warp_frame(rng)})
        for f in frames:
            f["scene_id"] = house.scene_id
        return frames


# ------------------------------------------------------------------------------ workers

_WORKER: dict = {}


def _worker_init(cfg: FrameOptions, encode: bool) -> None:
    _WORKER.update(recorder=FrameRecorder(cfg), encode=encode)


def _run_unit(unit) -> list:
    frames = _WORKER["recorder"].record_house(*unit)
    if not _WORKER["encode"]:
        return frames
    from imaginenav_data.frames import encode_frame

    return [(f, encode_frame(scene_id=f["scene_id"], source=f["source"], pose=f["pose"], pitch=f["pitch"],
                             rgb=f["rgb"], depth=f["depth"], label=f["label"], instance=f["instance"]))
            for f in frames]


def _close_worker() -> None:
    rec = _WORKER.pop("recorder", None)
    if rec is not None:
        rec.close()
    _WORKER.clear()


def record_frames(cfg: FrameOptions, house_seeds, *, workers: int = 1, progress: bool = False, desc: str = "frames"):
    """The frames of ``house_seeds`` in memory (a list of dicts, see :meth:`FrameRecorder.record_house`)."""
    from tqdm import tqdm

    from imaginenav_data.parallel import ordered_map

    cfg.validate()
    units = house_units(house_seeds, cfg)
    out: list[dict] = []
    results = ordered_map(_run_unit, units, workers, initializer=_worker_init, initargs=(cfg, False))
    try:
        with tqdm(total=cfg.frames, desc=desc, unit="frame", disable=not progress) as bar:
            for frames in results:
                out += frames
                bar.update(len(frames))
    finally:
        results.close()
        _close_worker()
    return out


# ------------------------------------------------------------------------------ the dataset


def _examples_png(path, frames: list[dict], n_classes: int) -> None:
    """Columns of (RGB over its label map) for up to 3 frames of each source."""
    import cv2

    from imaginenav_data.frames import colour_labels

    cols = []
    for src in ("random", "demo", "warp"):
        cols += [f for f in frames if f["source"] == src][:3]
    if not cols:
        return
    tiles = [np.concatenate([f["rgb"], colour_labels(f["label"], n_classes)], axis=0) for f in cols]
    cv2.imwrite(str(path), np.concatenate(tiles, axis=1)[..., ::-1])


def collect_frames(out, cfg: FrameOptions, house_seeds, *, workers: int = 1, overwrite: bool = False,
                   progress: bool = True, source: dict | None = None) -> dict:
    """Record ``cfg.frames`` labelled frames into the dataset folder ``out``; returns its card."""
    from tqdm import tqdm

    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_data.frames import FRAMES_FILE, FRAMES_FORMAT, IGNORE_INDEX, FrameWriter
    from imaginenav_data.parallel import ordered_map
    from imaginenav_eval.sim import GENERATOR_VERSION
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES, PERCEPTION_CLASSES

    cfg.validate()
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    units = house_units(house_seeds, cfg)
    meta = {"source": "imaginenav collect-frames", "config": dataclasses.asdict(cfg), "frames_from": source or {},
            "generator_version": GENERATOR_VERSION, "pitches_deg": [list(p) for p in PITCHES],
            "camera": {"hfov_deg": HFOV_DEG, "height_m": CAMERA_HEIGHT, "depth_range_m": list(DEPTH_RANGE),
                       "depth": "z-depth, clipped"}}
    n_cls = len(PERCEPTION_CLASSES)
    pixels = np.zeros(n_cls + 1, np.int64)
    counts = {"random": 0, "demo": 0, "warp": 0}
    goal_frames = dict.fromkeys(GOAL_CATEGORIES, 0)
    examples: list[dict] = []
    houses = []
    t0 = time.perf_counter()
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        writer = FrameWriter(tmp, PERCEPTION_CLASSES, meta)
        results = ordered_map(_run_unit, units, workers, window=2 * workers + 1, initializer=_worker_init,
                              initargs=(cfg, True))
        try:
            bar = tqdm(total=cfg.frames, desc="collect-frames", unit="frame", disable=not progress)
            for unit, rows in zip(units, results):
                houses.append(unit[0])
                for f, row in rows:
                    writer.add(row)
                    lab = f["label"]
                    pixels += np.bincount(np.where(lab == IGNORE_INDEX, n_cls, lab).ravel(), minlength=n_cls + 1)
                    counts[f["source"]] += 1
                    for c in GOAL_CATEGORIES:
                        goal_frames[c] += int(np.any(lab == PERCEPTION_CLASSES.index(c)))
                    if sum(1 for e in examples if e["source"] == f["source"]) < 3:
                        examples.append(f)
                bar.update(len(rows))
                bar.set_postfix(frames_per_s=f"{writer.num_frames / max(time.perf_counter() - t0, 1e-9):.0f}")
            bar.close()
            writer.close()
        except BaseException:
            writer.abort()
            raise
        finally:
            results.close()
            _close_worker()
        seconds = time.perf_counter() - t0
        _examples_png(tmp / "examples.png", examples, n_cls)
        total = max(int(pixels.sum()), 1)
        card = make_card(
            "frames-dataset", config=dataclasses.asdict(cfg), format=FRAMES_FORMAT, frames_from=source or {},
            generator_version=GENERATOR_VERSION, frames=writer.num_frames, houses=len(houses),
            house_seeds=[min(houses), max(houses)], frames_by_source=counts, classes=list(PERCEPTION_CLASSES),
            ignore_index=IGNORE_INDEX, pixel_share={c: round(float(pixels[i]) / total, 6)
                                                     for i, c in enumerate(PERCEPTION_CLASSES)}
            | {"ignore": round(float(pixels[-1]) / total, 6)},
            frames_with_goal_category=goal_frames, camera=meta["camera"], pitches_deg=meta["pitches_deg"],
            privileged_labels="the simulator's own instance/category maps (ground truth, for training)",
            seconds=round(seconds, 2), frames_per_s=round(writer.num_frames / max(seconds, 1e-9), 2),
            workers=workers, files=[FRAMES_FILE, "examples.png", "card.json"])
        write_json(tmp / "card.json", card)
    return card
