"""``imaginenav collect-instances``: object-instance crops from the simulator for the InsINav matcher.

In each house of the split, every ObjectNav-category instance that an agent can see (it has view
points in the main region) is recorded twice over:

* its **goal image**, rendered exactly as ``sim episodes`` renders an InsINav goal image (a level camera
  at one of the instance's view points 0.8-1.6 m away with a clear line of sight, looking at its
  centre: :func:`imaginenav_eval.sim.episodes._goal_image_pose`), cut to a ``goal`` crop;
* ``views_per_instance`` **views** toward it from random navigable points 0.5-``max_distance`` m away,
  the heading off the instance's bearing by up to ±25° (so it is not always centred) and a pitch drawn
  from :data:`imaginenav_eval.demonstrators.frames.PITCHES` (mostly level).

Every goal-category instance visible in a rendered frame with at least ``min_pixels`` pixels (at
128x128, scaled with the frame area) with a measured depth is cut to a crop
(:func:`imaginenav_data.instances.crop_instance`, the agent's crop too), so one view toward a chair
also gives crops of the other chair beside it: the hard negatives (same category, another
instance; our chairs, beds and sofas have per-instance fabric and wood variants) come with the
positives. Labels are the simulator's ground truth (training data).

:func:`view_pose_toward` and :func:`visible_instances` also serve ``imaginenav eval matcher``.
Every house is seeded on its own (``[seed, house seed]``), so the crops do not depend on ``-j``.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.sim import CAMERA_HEIGHT, DEPTH_RANGE, HFOV_DEG

VIEW_MIN_DISTANCE = 0.5
HEADING_JITTER = math.radians(25.0)
RENDER_OUTPUTS = ("rgb", "depth", "instance")


@dataclasses.dataclass
class InstanceOptions:
    houses: int = 200
    views_per_instance: int = 8
    size: int = 128
    crop_size: int = 64
    min_pixels: int = 30
    max_distance: float = 4.0
    # the crop's context: 0.5 (half the instance's larger side on each side) trained the better matcher of
    # docs/matcher.md; crops.parquet records it, and CROP_MARGIN (0.15) stays the fallback for data without it
    margin: float = 0.5
    seed: int = 0

    def validate(self) -> None:
        if self.houses < 1:
            raise UserError(f"--houses {self.houses}: must be at least 1")
        if not 1 <= self.views_per_instance <= 100:
            raise UserError(f"--views-per-instance {self.views_per_instance}: choose 1..100")
        if not 32 <= self.size <= 1024:
            raise UserError(f"--size {self.size}: choose 32..1024 pixels")
        if not 16 <= self.crop_size <= 256:
            raise UserError(f"--crop-size {self.crop_size}: choose 16..256 pixels")
        if self.min_pixels < 1:
            raise UserError(f"--min-pixels {self.min_pixels}: must be at least 1")
        if not (math.isfinite(self.max_distance) and self.max_distance > VIEW_MIN_DISTANCE + 0.25):
            raise UserError(f"--max-distance {self.max_distance}: must exceed {VIEW_MIN_DISTANCE + 0.25} m")
        if not (math.isfinite(self.margin) and 0.0 <= self.margin <= 2.0):
            raise UserError(f"--margin {self.margin}: choose 0..2 (a share of the box's larger side)")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: seeds are non-negative integers")


def scaled_min_pixels(min_pixels_128: float, h: int, w: int) -> int:
    return max(1, int(round(float(min_pixels_128) * h * w / (128 * 128))))


def seen_instances(house) -> list:
    """The goal-category objects an agent can see (view points in the main region), in id order."""
    from imaginenav_eval.sim.episodes import object_view_points

    main = house.navgrid.main_region()
    return [o for o in house.objects if o.is_goal_category and object_view_points(house, o.id)[main].any()]


def view_pose_toward(house, obj, rng, max_distance: float = 4.0) -> np.ndarray | None:
    """A random navigable camera pose 0.5-``max_distance`` m from ``obj``'s centre, its heading the bearing
    to the centre ± up to 25°; None when no navigable cell is that near."""
    grid = house.navgrid
    cache = grid._fields.setdefault(("instance-view-cells", obj.id, round(max_distance, 3)), {})
    if "rc" not in cache:
        rr, cc = np.nonzero(grid.main_region())
        x, y = grid.cell_center(rr, cc)
        d = np.hypot(x - obj.center[0], y - obj.center[1])
        keep = (d >= VIEW_MIN_DISTANCE) & (d <= max_distance)
        cache["rc"] = (x[keep], y[keep])
    x, y = cache["rc"]
    if len(x) == 0:
        return None
    k = int(rng.integers(len(x)))
    yaw = math.atan2(obj.center[1] - y[k], obj.center[0] - x[k]) + float(rng.uniform(-HEADING_JITTER,
                                                                                     HEADING_JITTER))
    return np.array([float(x[k]), float(y[k]), yaw])


def instance_look(obj) -> str:
    """What an instance looks like: its material variant and model size (rotation-free), as one string. Two
    instances of one house with the same category and look are identical twins."""
    x0, y0, x1, y1, h = obj.bbox
    w, d = sorted((round(x1 - x0, 2), round(y1 - y0, 2)))
    return f"{obj.variant}|{w:.2f}x{d:.2f}x{h:.2f}"


def random_pitch(rng) -> float:
    from imaginenav_eval.demonstrators.frames import PITCHES

    (deg,) = rng.choice([p for p, _ in PITCHES], 1, p=[w for _, w in PITCHES])
    return math.radians(float(deg))


def visible_instances(instance, depth, ids, min_pixels: int) -> dict[int, np.ndarray]:
    """{id: bool mask} of the ``ids`` with at least ``min_pixels`` pixels with a measured depth."""
    inst = np.asarray(instance)
    d = np.asarray(depth)
    measured = np.isfinite(d) & (d > 0) & (d < DEPTH_RANGE[1] - 1e-4)
    out = {}
    present = np.unique(inst[measured])
    for i in ids:
        if i in present:
            m = (inst == i) & measured
            if int(m.sum()) >= min_pixels:
                out[int(i)] = m
    return out


class InstanceRecorder:
    """Renders one house after another (one simulator)."""

    def __init__(self, cfg: InstanceOptions):
        import os

        os.environ.setdefault("LP_NUM_THREADS", "0")
        from imaginenav_eval.sim.env import NavEnv

        self.cfg = cfg
        self.env = NavEnv(width=cfg.size, height=cfg.size, outputs=("rgb", "depth", "instance"))

    def close(self) -> None:
        self.env.close()

    def _render(self, pose, pitch: float) -> dict:
        return self.env.renderer.render(pose[0], pose[1], pose[2], pitch=pitch, outputs=RENDER_OUTPUTS)

    def record_house(self, house_seed: int) -> list[dict]:
        """The crops of one house: dicts of the schema's fields (arrays not yet encoded)."""
        from imaginenav_data.instances import crop_instance
        from imaginenav_eval.sim.episodes import _goal_image_pose

        cfg = self.cfg
        house = self.env.load_house(house_seed)
        rng = np.random.default_rng([cfg.seed, int(house_seed), 0x1A57])
        objs = seen_instances(house)
        ids = [o.id for o in objs]
        by_id = {o.id: o for o in objs}
        need = scaled_min_pixels(cfg.min_pixels, cfg.size, cfg.size)
        crops: list[dict] = []
        frame = 0
        for o in objs:
            shots = [("goal", _goal_image_pose(house, o.id, rng), 0.0)]
            for _ in range(cfg.views_per_instance):
                pose = view_pose_toward(house, o, rng, cfg.max_distance)
                if pose is not None:
                    shots.append(("view", pose, random_pitch(rng)))
            for source, pose, pitch in shots:
                v = self._render(pose, pitch)
                vis = visible_instances(v["instance"], v["depth"], ids, need)
                for i, m in vis.items():
                    # another instance in a goal image is just a view of that one
                    src = "goal" if source == "goal" and i == o.id else "view"
                    c = crop_instance(v["rgb"], m, size=cfg.crop_size, margin=cfg.margin)
                    ob = by_id[i]
                    crops.append({"scene_id": house.scene_id, "object_id": i, "category": ob.category,
                                  "look": instance_look(ob),
                                  "source": src, "frame": frame, "pixels": int(m.sum()),
                                  "distance": float(math.hypot(ob.center[0] - pose[0], ob.center[1] - pose[1])),
                                  "pitch": float(pitch), "rgb": c[0], "mask": c[1]})
                frame += 1
        return crops


_WORKER: dict = {}


def _worker_init(cfg: InstanceOptions) -> None:
    _WORKER.update(recorder=InstanceRecorder(cfg))


def _run_unit(seed: int) -> list:
    from imaginenav_data.instances import encode_crop

    return [(c, encode_crop(**c)) for c in _WORKER["recorder"].record_house(seed)]


def _close_worker() -> None:
    rec = _WORKER.pop("recorder", None)
    if rec is not None:
        rec.close()
    _WORKER.clear()


def _examples_png(path, crops: list[dict], n: int = 6) -> None:
    """One row per instance (up to ``n`` with a goal crop): its goal crop, then up to 5 of its views."""
    import cv2

    goals = [c for c in crops if c["source"] == "goal"][:n]
    rows = []
    for g in goals:
        views = [c for c in crops if c["source"] == "view" and c["scene_id"] == g["scene_id"]
                 and c["object_id"] == g["object_id"]][:5]
        tiles = [g["rgb"]] + [c["rgb"] for c in views]
        tiles += [np.zeros_like(g["rgb"])] * (6 - len(tiles))
        rows.append(np.concatenate(tiles, axis=1))
    if rows:
        cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])


def collect_instances(out, cfg: InstanceOptions, house_seeds, *, workers: int = 1, overwrite: bool = False,
                      progress: bool = True, source: dict | None = None) -> dict:
    """Record the instance crops of the first ``cfg.houses`` of ``house_seeds`` into ``out``; returns its card."""
    from tqdm import tqdm

    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_data.instances import CROPS_FILE, CROPS_FORMAT, CropWriter
    from imaginenav_data.parallel import ordered_map
    from imaginenav_eval.sim import GENERATOR_VERSION
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES

    cfg.validate()
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    seeds = [int(s) for s in house_seeds][:cfg.houses]
    if len(seeds) < cfg.houses:
        raise UserError(f"--houses {cfg.houses}: the split has only {len(seeds)} houses")
    meta = {"source": "imaginenav collect-instances", "config": dataclasses.asdict(cfg), "crops_from": source or {},
            "generator_version": GENERATOR_VERSION,
            "camera": {"hfov_deg": HFOV_DEG, "height_m": CAMERA_HEIGHT, "depth_range_m": list(DEPTH_RANGE)}}
    by_source = {"goal": 0, "view": 0}
    by_category = dict.fromkeys(GOAL_CATEGORIES, 0)
    instances: set = set()
    examples: list[dict] = []
    t0 = time.perf_counter()
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        writer = CropWriter(tmp, GOAL_CATEGORIES, meta)
        results = ordered_map(_run_unit, seeds, workers, window=2 * workers + 1, initializer=_worker_init,
                              initargs=(cfg,))
        try:
            bar = tqdm(total=len(seeds), desc="collect-instances", unit="house", disable=not progress)
            for rows in results:
                for c, row in rows:
                    writer.add(row)
                    by_source[c["source"]] += 1
                    by_category[c["category"]] += 1
                    instances.add((c["scene_id"], c["object_id"]))
                    if len(examples) < 400:
                        examples.append(c)
                bar.update(1)
                bar.set_postfix(crops=writer.num_crops)
            bar.close()
            writer.close()
        except BaseException:
            writer.abort()
            raise
        finally:
            results.close()
            _close_worker()
        seconds = time.perf_counter() - t0
        if writer.num_crops == 0:
            raise UserError(f"{out}: no instance was visible in {len(seeds)} houses (nothing written)")
        _examples_png(tmp / "examples.png", examples)
        card = make_card(
            "instance-crops-dataset", config=dataclasses.asdict(cfg), format=CROPS_FORMAT, crops_from=source or {},
            generator_version=GENERATOR_VERSION, crops=writer.num_crops, houses=len(seeds),
            house_seeds=[min(seeds), max(seeds)], instances=len(instances), crops_by_source=by_source,
            crops_by_category=by_category, classes=list(GOAL_CATEGORIES), camera=meta["camera"],
            privileged_labels="the simulator's own instance maps (ground truth, for training)",
            seconds=round(seconds, 2), crops_per_s=round(writer.num_crops / max(seconds, 1e-9), 2),
            workers=workers, files=[CROPS_FILE, "examples.png", "card.json"])
        write_json(tmp / "card.json", card)
    return card
