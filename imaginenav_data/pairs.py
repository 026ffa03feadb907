"""The Where2Imagine pair dataset builder: trajectories in, (O_t, P_t+T) pairs split by scene out.

``build_pair_dataset`` reads every episode (in parallel), applies the pair rule
(:mod:`imaginenav_data.pair_rule`) to each, prepares the kept images, splits the episodes by scene
into train and val, writes both splits (:mod:`imaginenav_data.pair_datasets`), the target
statistics, the figures and the card; ``inspect_input`` is the same pass without writing
(``--dry-run``). The camera the card records is resolved from the options, the input's own
record, or the simulator's default (``resolve_camera``).

The split is made by scene (no scene in two splits): the sorted unique scene ids are shuffled
with ``numpy.random.default_rng(seed)`` and the first ``round(val_fraction * scenes)`` (at least
one when ``val_fraction > 0`` and there are two or more scenes; never all of them) go to ``val``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from imaginenav_data import encoding, parquet_trajectories
from imaginenav_data.cards import atomic_output_dir, make_card, write_json
from imaginenav_data.errors import UserError, first_line
from imaginenav_data.pair_rule import DROP_KEYS, PairOptions, select_pairs
from imaginenav_data.parallel import ordered_map
from imaginenav_data.schema import TrajectoryError
from imaginenav_data.trajectories import EpisodeRef, ReadOptions, list_episodes, read_episode

SPLITS = ("train", "val")


# --------------------------------------------------------------------------- per-episode work


@dataclass
class EpisodeResult:
    episode_id: str
    scene_id: str
    num_frames: int
    goal: dict
    success: bool
    counts: dict
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    target_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    mean_depth: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    pitch_deg: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # camera pitch of O_t
    images: list = field(default_factory=list)
    target_images: list | None = None  # the image of O_t+T per pair (with_target_image)
    size: tuple[int, int] = (0, 0)  # stored (height, width)
    src_size: tuple[int, int] = (0, 0)  # source (height, width)
    error: str | None = None
    user_error: bool = False


def process_episode(ref: EpisodeRef, opts: ReadOptions, cfg: PairOptions) -> EpisodeResult:
    """Read one episode, apply the pair rule, prepare the kept images. Errors come back in ``.error``."""
    try:
        return _process(ref, opts, cfg)
    except TrajectoryError as exc:
        return EpisodeResult(ref.episode_id, ref.scene_id, ref.num_frames, ref.goal, ref.success, {},
                             error=first_line(exc))
    except UserError as exc:
        return EpisodeResult(ref.episode_id, ref.scene_id, ref.num_frames, ref.goal, ref.success, {},
                             error=first_line(exc), user_error=True)


def _frame_pitch(info: dict, n: int, where: str) -> np.ndarray:
    """Per-frame camera pitch (degrees, + up) from ``info["camera_pitch_deg"]`` (Habitat-Web's
    LOOK_UP/LOOK_DOWN); zeros when absent."""
    p = (info or {}).get("camera_pitch_deg")
    if p is None:
        return np.zeros(n)
    try:
        arr = np.asarray(p, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise TrajectoryError(f"{where}: info.camera_pitch_deg must be a list of numbers") from None
    if len(arr) != n or not np.isfinite(arr).all():
        raise TrajectoryError(f"{where}: info.camera_pitch_deg has {len(arr)} values for {n} frames "
                              "(or non-finite ones)")
    return arr


def _process(ref: EpisodeRef, opts: ReadOptions, cfg: PairOptions) -> EpisodeResult:
    T = int(cfg.horizon)
    if ref.format == "parquet":
        # Fast path: depth only where the rule needs it, RGB stays PNG bytes unless resized.
        meta = ref.where["meta"]
        plain = cfg.resample == "none" and cfg.horizon_m is None  # candidates are frames 0 .. n-T-1
        d = parquet_trajectories.read_row_group(ref.source, ref.where["row_group"], meta,
                                                rgb="none" if cfg.rgb_output == "none" else "bytes",
                                                depth_frames=max(int(meta["num_frames"]) - T, 0) if plain else None)
        pose, depth, stored = d["pose"], d["depth"], d["rgb"]
        goal, success = dict(d.get("goal") or {}), bool(d.get("success", False))
        where = f"{ref.source}: episode {ref.episode_id!r}"
        pitch = _frame_pitch(d.get("info"), len(pose), where)
        h, w = d["height"], d["width"]

        def frame(t: int):
            return parquet_trajectories.decode_frame(stored[t], where, t, (h, w))
    else:
        ep = read_episode(ref, opts)
        where = ref.source
        pose, depth, goal, success = ep.pose, ep.depth, ep.goal, ep.success
        pitch = _frame_pitch(ep.info, len(pose), f"{where}: episode {ref.episode_id!r}")
        h, w = ep.rgb.shape[1:3]
        stored = None

        def frame(t: int):
            return ep.rgb[t]

    sel = select_pairs(pose, depth, cfg)
    size = cfg.image_size  # (width, height)
    out_hw = (h, w) if size is None else (int(size[1]), int(size[0]))
    passthrough = stored is not None and cfg.rgb_output == "png" and out_hw == (h, w)

    def image(t: int):
        if passthrough:  # the stored PNG is copied, after a full decode to validate it
            parquet_trajectories.check_frame(stored[t], where, t, (h, w))
            return stored[t]
        img = encoding.resize_rgb(frame(t), size, cfg.resize)
        return encoding.encode_png_rgb(img, cfg.png_level) if cfg.rgb_output == "png" else img

    if cfg.rgb_output == "none":
        images, target_images = [None] * len(sel.frames), None
    else:
        images = [image(t) for t in sel.frames.tolist()]
        target_images = [image(t) for t in sel.target_frames.tolist()] if cfg.with_target_image else None
    return EpisodeResult(
        episode_id=ref.episode_id,
        scene_id=ref.scene_id,
        num_frames=len(pose),
        goal=goal,
        success=success,
        counts=sel.counts,
        frames=sel.frames,
        target_frames=sel.target_frames,
        targets=sel.targets.astype(np.float32),
        mean_depth=sel.mean_depth.astype(np.float32),
        pitch_deg=pitch[sel.frames].astype(np.float32),
        images=images,
        target_images=target_images,
        size=out_hw,
        src_size=(int(h), int(w)),
    )




# ------------------------------------------------------------------------------------- splits


def split_scenes(scene_ids: Iterable[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """(train scenes, val scenes), deterministic from ``seed``; see the module docstring."""
    scenes = sorted(set(str(s) for s in scene_ids))
    n = len(scenes)
    if not (0.0 <= val_fraction < 1.0):
        raise UserError(f"--val-fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0 if n < 2 else n_val
    order = np.random.default_rng(seed).permutation(n)
    val = sorted(scenes[i] for i in order[:n_val])
    vset = set(val)
    return [s for s in scenes if s not in vset], val


# ------------------------------------------------------------------------------ running stats


class RunningStats:
    """Per-component count/mean/M2/min/max, merged episode by episode (Chan et al.)."""

    def __init__(self, dim: int = 3):
        self.n = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        k = len(x)
        if k == 0:
            return
        mb = x.mean(axis=0)
        m2b = ((x - mb) ** 2).sum(axis=0)
        n = self.n + k
        delta = mb - self.mean
        self.mean = self.mean + delta * (k / n)
        self.m2 = self.m2 + m2b + delta**2 * (self.n * k / n)
        self.n = n
        self.min = np.minimum(self.min, x.min(axis=0))
        self.max = np.maximum(self.max, x.max(axis=0))

    def summary(self, names) -> dict | None:
        if self.n == 0:
            return None
        std = np.sqrt(self.m2 / self.n)
        return {
            "count": self.n,
            "names": list(names),
            "mean": [float(v) for v in self.mean],
            "std": [float(v) for v in std],
            "min": [float(v) for v in self.min],
            "max": [float(v) for v in self.max],
        }


class Reservoir:
    """Uniform sample of at most ``k`` items from a stream, deterministic from ``seed``."""

    def __init__(self, k: int, seed: int):
        self.k = int(k)
        self.rng = np.random.default_rng(seed)
        self.items: list = []
        self.seen = 0

    def offer(self, count: int, get: Callable[[int], object]) -> None:
        if count <= 0 or self.k <= 0:
            return
        start = self.seen
        self.seen += count
        fill = max(0, min(self.k - len(self.items), count))
        for i in range(fill):
            self.items.append(get(i))
        if fill == count:
            return
        idx = np.arange(start + fill, start + count)
        draws = self.rng.integers(0, idx + 1)
        for i, j in zip((idx - start)[draws < self.k].tolist(), draws[draws < self.k].tolist()):
            self.items[j] = get(i)


# ------------------------------------------------------------------------------------ builder


@dataclass(frozen=True)
class BuildOptions:
    """Everything ``imaginenav build-dataset`` takes besides the input and output paths."""

    pair: PairOptions = PairOptions()
    val_fraction: float = 0.1
    seed: int = 0
    format: str = "parquet"  # parquet | lerobot
    workers: int = 1
    skip_bad_episodes: bool = False
    overwrite: bool = False
    examples: int = 8
    scatter_points: int = 20000
    fps: int = 10  # LeRobot output only (one frame per pair)
    hfov_deg: float | None = None  # None: the input's recorded camera, else camera.HFOV_DEG
    camera_height_m: float | None = None  # None: the input's recorded camera, else camera.CAMERA_HEIGHT_M

    def check(self) -> "BuildOptions":
        if self.format not in ("parquet", "lerobot"):
            raise UserError(f"unknown --format {self.format!r} (choose parquet or lerobot)")
        if self.workers < 1:
            raise UserError(f"-j/--workers must be >= 1, got {self.workers}")
        if not (0.0 <= self.val_fraction < 1.0):
            raise UserError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        if self.seed < 0:
            raise UserError(f"--seed must be >= 0, got {self.seed}")
        if self.examples < 0:
            raise UserError(f"--examples must be >= 0, got {self.examples}")
        if self.scatter_points < 0:
            raise UserError(f"scatter_points must be >= 0, got {self.scatter_points}")
        if self.fps < 1:
            raise UserError(f"fps must be >= 1, got {self.fps}")
        if self.hfov_deg is not None:
            _check_hfov(self.hfov_deg, "--hfov")
        if self.camera_height_m is not None:
            _check_height(self.camera_height_m, "--camera-height")
        return self


def _check_hfov(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0.0 < v < 180.0):
        raise UserError(f"{where}: the horizontal field of view must be a number of degrees in (0, 180), got {v!r}")
    return float(v)


def _check_height(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0.0):
        raise UserError(f"{where}: the camera height must be a positive number of metres, got {v!r}")
    return float(v)


def _input_card(path) -> dict | None:
    """The trajectory dataset's own card (what made the input), when it has one."""
    import json

    path = Path(path)
    for cand in ((path.parent / "card.json",) if path.is_file() else (path / "card.json",)):
        if cand.is_file():
            try:
                return json.loads(cand.read_text())
            except (OSError, ValueError):
                return None
    return None


def input_camera(path, input_format: str) -> tuple[dict, str] | None:
    """The camera an input records about itself, ``(camera dict, where)``, or None.

    Our parquet trajectories: the writer meta's ``camera`` in each file's footer
    (``imaginenav.meta``; collect-demos writes ``{"hfov_deg", "height_m", ...}``); files that
    disagree are an error. Our LeRobot trajectories: ``meta/imaginenav.json``'s ``meta.camera``.
    Foreign LeRobot and Habitat-Web inputs record none.
    """
    path = Path(path)
    if input_format == "parquet":
        found = None
        for file in parquet_trajectories.parquet_files(path):
            cam = parquet_trajectories.read_file_meta(file).get("camera")
            if cam is None:
                continue
            if not isinstance(cam, dict):
                raise UserError(f"{file}: footer imaginenav.meta: 'camera' must be an object, got {cam!r}")
            if found is None:
                found = (cam, f"{file} (footer imaginenav.meta, camera)", file)
            elif _cam_values(cam) != _cam_values(found[0]):
                raise UserError(
                    f"{file}: records camera {_cam_values(cam)} but {found[2]} records {_cam_values(found[0])} "
                    f"(hfov_deg, height_m); build them separately"
                )
        return None if found is None else found[:2]
    if input_format == "lerobot":
        from imaginenav_data.lerobot_trajectories import FORMAT_TAG, META_FILE, read_sidecar

        meta, _ = read_sidecar(path)
        if meta and str(meta.get("format", "")).split("/")[0] == FORMAT_TAG.split("/")[0]:
            cam = (meta.get("meta") or {}).get("camera")
            if cam is None:
                return None
            side = path / "meta" / META_FILE
            if not isinstance(cam, dict):
                raise UserError(f"{side}: meta.camera must be an object, got {cam!r}")
            return cam, f"{side} (meta.camera)"
    return None


def _cam_values(cam: dict) -> tuple:
    return cam.get("hfov_deg"), cam.get("height_m")


def resolve_camera(options: BuildOptions, found: tuple[dict, str] | None) -> dict:
    """The camera model of the dataset (the card's ``camera``, and the example plot's): each of
    ``hfov_deg`` / ``height_m`` comes from the option when given, else from the input's record,
    else the simulator's default; ``source`` says which, per field."""
    from imaginenav_data import camera

    cam_in, where = found if found is not None else ({}, None)
    out: dict = {"source": {}}
    for key, opt, name, default, check in (
        ("hfov_deg", options.hfov_deg, "--hfov", camera.HFOV_DEG, _check_hfov),
        ("height_m", options.camera_height_m, "--camera-height", camera.CAMERA_HEIGHT_M, _check_height),
    ):
        if opt is not None:
            out[key], out["source"][key] = float(opt), f"option {name}"
        elif key in cam_in:
            out[key], out["source"][key] = check(cam_in[key], f"{where}: {key}"), f"input: {where}"
        else:
            out[key], out["source"][key] = float(default), "default (the imaginenav simulator's camera)"
    out["pitch_deg"] = 0.0
    if cam_in:
        out["input_camera"] = {k: cam_in[k] for k in ("hfov_deg", "height_m") if k in cam_in}
    return out


def _abort_unclosed(writers: dict) -> None:
    """Runs when the build's ExitStack unwinds (before the temporary folder is deleted on an
    error): writers still open are aborted; closed ones are left alone."""
    for w in writers.values():
        w.abort()  # a no-op for a closed writer


def _no_pairs_message(input_path, what: str, c: dict, n_scenes: int, drop_keys=DROP_KEYS) -> str:
    drops = ", ".join(f"{c[k]} by {k[len('dropped_'):].replace('dtheta', '|dtheta|')}" for k in drop_keys)
    msg = (f"{input_path}: {what} has no pairs: its {c['episodes']} episodes ({n_scenes} scenes, "
           f"{c['frames']} frames) lost every frame ({drops})")
    if c["skipped"]:
        msg += f"; {c['skipped']} bad episodes were skipped (--skip-bad-episodes)"
    return msg + "; nothing to train on (check --horizon, the filters, --val-fraction or the input)"


class _CountingWriter:
    """Stands in for a pair writer in a dry run: counts, writes nothing."""

    def __init__(self):
        self.num_pairs = 0

    def add(self, result) -> None:
        self.num_pairs += len(result.frames)

    def close(self) -> None:
        pass

    def abort(self) -> None:
        pass


def split_warnings(input_path, refs, read_options: ReadOptions, train_scenes, val_scenes,
                   val_fraction: float) -> list[str]:
    """Warnings about the train/val split that a user should act on (scene leakage, empty val)."""
    out = []
    if refs and refs[0].format == "lerobot":
        from imaginenav_data.trajectories import _lerobot_source

        keys = _lerobot_source(str(input_path), read_options).keys
        if keys.scene is None and not keys.ours and len(refs) > 1:
            out.append(
                f"{input_path}: no --scene-key, so each of the {len(refs)} episodes is its own scene and "
                f"episodes recorded in one room can land in both train and val (leakage); pass "
                f"--scene-key FEATURE (a per-frame feature naming the room/map/building)"
            )
    n = len(train_scenes) + len(val_scenes)
    if val_fraction > 0 and not val_scenes:
        out.append(
            f"{input_path}: the val split is empty: the input has {n} scene{'' if n == 1 else 's'} "
            f"({', '.join(list(train_scenes)[:3])}{', ...' if n > 3 else ''}) and a scene is never split; "
            f"record episodes in more scenes, or pass --val-fraction 0 to build train only"
        )
    return out


def effective_camera(hfov_deg: float, src_w: int, src_h: int, out_w: int, out_h: int, mode: str):
    """(hfov_deg, (region_w, region_h)) of a stored image: the camera model after ``--resize``."""
    from imaginenav_data import encoding as _enc

    rw, rh = _enc.resize_region(src_w, src_h, out_w, out_h, mode) if (out_w, out_h) != (src_w, src_h) \
        else (float(src_w), float(src_h))
    if rw == src_w:
        return float(hfov_deg), (rw, rh)
    return math.degrees(2 * math.atan(math.tan(math.radians(hfov_deg) / 2) * rw / src_w)), (rw, rh)


def inspect_input(input_path, options: BuildOptions = BuildOptions(), read_options: ReadOptions | None = None,
                  *, progress: bool | None = None) -> dict:
    """What ``build-dataset`` would do with ``input_path``, without writing anything: resolved
    keys, pose layout, camera, scenes, the split, warnings and the pair counts of every filter."""
    return build_pair_dataset(input_path, None, options, read_options, progress=progress, dry_run=True)


def build_pair_dataset(input_path, out, options: BuildOptions = BuildOptions(),
                       read_options: ReadOptions | None = None, *, progress: bool | None = None,
                       dry_run: bool = False) -> dict:
    """Build the Where2Imagine pair dataset of ``input_path`` into the folder ``out``; return its card.

    The output appears under its final name only when complete. ``out`` must not be, lie inside
    or contain the input (or the Habitat-Web frames folder). A build whose train split (or
    whole output) has no pairs is an error. ``progress``: show a tqdm bar (``None``: only when
    stderr is a terminal). ``read_options``: how to read the input (``None``: the defaults).
    """
    from imaginenav_data.cards import check_output_not_input

    if read_options is None:
        read_options = ReadOptions()
    started = time.time()
    options.check()
    rgb_output = "none" if dry_run else ("array" if options.format == "lerobot" else "png")
    pair_cfg = dataclasses.replace(options.pair, rgb_output=rgb_output).check()
    drop_keys = pair_cfg.drop_keys()
    inputs = [input_path]
    if not dry_run:
        out = Path(out)
        if Path(input_path).exists():
            check_output_not_input(out, inputs)
        # frames are looked up by exact names: OUT may sit inside the frames folder, not replace it
        check_output_not_input(out, [read_options.habitat_frames], option="--out", allow_inside=True)
        if out.exists() and not options.overwrite:
            raise FileExistsError(f"{out}: output already exists (pass --overwrite to replace it)")

    refs = list_episodes(input_path, read_options)
    if not refs:
        raise UserError(f"{input_path}: no episodes found")
    input_format = refs[0].format
    train_scenes, val_scenes = split_scenes((r.scene_id for r in refs), options.val_fraction, options.seed)
    val_set = set(val_scenes)
    total_frames = sum(r.num_frames for r in refs)
    cam = resolve_camera(options, input_camera(input_path, input_format))
    config = {
        "input": str(input_path),
        "input_format": input_format,
        "read_options": dataclasses.asdict(read_options),
        "pair_rule": dataclasses.replace(pair_cfg, rgb_output="png").as_dict() if dry_run else pair_cfg.as_dict(),
        "val_fraction": options.val_fraction,
        "seed": options.seed,
        "format": options.format,
        "workers": options.workers,
        "skip_bad_episodes": options.skip_bad_episodes,
        "camera": {k: cam[k] for k in ("hfov_deg", "height_m", "source")},
    }
    file_config = {k: v for k, v in config.items() if k != "workers"}  # what goes inside data files
    input_info = {"path": str(input_path), "format": input_format, "episodes": len(refs), "frames": total_frames,
                  "scenes": len(train_scenes) + len(val_scenes), "card": _input_card(input_path)}
    if input_format == "lerobot":
        from imaginenav_data.trajectories import _lerobot_source

        input_info["lerobot_keys"] = dataclasses.asdict(_lerobot_source(str(input_path), read_options).keys)
    warnings = split_warnings(input_path, refs, read_options, train_scenes, val_scenes, options.val_fraction)

    counts = {"frames_read": 0, **{k: 0 for k in drop_keys},
              "kept": {s: 0 for s in SPLITS}, "kept_total": 0, "episodes_read": 0, "episodes_skipped": 0}
    by_split = {s: {"episodes": 0, "frames": 0, **{k: 0 for k in drop_keys}, "kept": 0, "skipped": 0} for s in SPLITS}
    stats = {s: RunningStats() for s in SPLITS}
    scatter = Reservoir(options.scatter_points, options.seed + 1)
    examples = Reservoir(options.examples, options.seed + 2)
    skipped: list[dict] = []
    image_sizes: set[tuple[int, int]] = set()
    src_sizes: set[tuple[int, int]] = set()
    pitched = 0

    from tqdm import tqdm

    bar = tqdm(total=total_frames, unit="frame", unit_scale=True, desc="inspect" if dry_run else "build-dataset",
               dynamic_ncols=True,
               disable=(not sys.stderr.isatty()) if progress is None else (not progress), file=sys.stderr)
    work = functools.partial(process_episode, opts=read_options, cfg=pair_cfg)
    t0 = time.time()
    with contextlib.ExitStack() as stack:
        stack.callback(bar.close)
        tgt_img = pair_cfg.with_target_image
        if dry_run:
            tmp = None
            writers = {s: _CountingWriter() for s in SPLITS}
        elif options.format == "parquet":
            from imaginenav_data.pair_datasets import ParquetPairWriter

            tmp = stack.enter_context(atomic_output_dir(out, overwrite=options.overwrite, inputs=inputs))
            writers = {s: ParquetPairWriter(tmp / s, {**file_config, "split": s}, with_target_image=tgt_img)
                       for s in SPLITS}
        else:
            from imaginenav_data.pair_datasets import LeRobotPairWriter

            tmp = stack.enter_context(atomic_output_dir(out, overwrite=options.overwrite, inputs=inputs))
            writers = {s: LeRobotPairWriter(tmp / s, {**file_config, "split": s}, fps=options.fps,
                                            with_target_image=tgt_img) for s in SPLITS}
        stack.callback(_abort_unclosed, writers)
        results = stack.enter_context(contextlib.closing(ordered_map(work, refs, options.workers)))
        for ref, res in zip(refs, results):
            split = "val" if ref.scene_id in val_set else "train"
            if res.error is not None:
                if res.user_error or not options.skip_bad_episodes:
                    raise (UserError if res.user_error else TrajectoryError)(res.error)
                skipped.append({"episode_id": ref.episode_id, "scene_id": ref.scene_id, "reason": res.error})
                counts["episodes_skipped"] += 1
                by_split[split]["skipped"] += 1
                bar.update(ref.num_frames)
                continue
            writers[split].add(res)
            if len(res.frames):
                image_sizes.add((res.size[1], res.size[0]))
                src_sizes.add((res.src_size[1], res.src_size[0]))
            c = res.counts
            counts["episodes_read"] += 1
            counts["frames_read"] += c["frames"]
            bs = by_split[split]
            bs["episodes"] += 1
            bs["frames"] += c["frames"]
            for key in drop_keys:
                counts[key] += c[key]
                bs[key] += c[key]
            counts["kept"][split] += c["kept"]
            counts["kept_total"] += c["kept"]
            bs["kept"] += c["kept"]
            stats[split].add(res.targets)
            pitched += int(np.count_nonzero(res.pitch_deg))
            scatter.offer(len(res.frames), lambda i, r=res: r.targets[i].copy())
            if not dry_run:
                ex_hfov, ex_region = effective_camera(cam["hfov_deg"], res.src_size[1], res.src_size[0],
                                                      res.size[1], res.size[0], pair_cfg.resize)
                examples.offer(len(res.frames), lambda i, r=res, s=split, hf=ex_hfov, reg=ex_region: {
                    "rgb": r.images[i], "target": r.targets[i].copy(), "src_size": reg, "hfov_deg": hf,
                    "pitch_deg": float(r.pitch_deg[i]),
                    "label": f"{s} {r.episode_id} t={int(r.frames[i])}→{int(r.target_frames[i])}"})
            bar.update(c["frames"])
            el = max(time.time() - t0, 1e-9)
            bar.set_postfix(pairs=counts["kept_total"], pairs_per_s=f"{counts['kept_total'] / el:.0f}", refresh=False)
        if counts["episodes_read"] == 0:
            raise UserError(f"{input_path}: every episode was skipped as bad ({len(skipped)}); nothing to build")
        if counts["kept_total"] == 0:
            total = {k: sum(by_split[s][k] for s in SPLITS) for k in by_split["train"]}
            raise UserError(_no_pairs_message(input_path, "the input", total, len(train_scenes) + len(val_scenes),
                                              drop_keys))
        if counts["kept"]["train"] == 0:
            raise UserError(_no_pairs_message(input_path, f"the train split ({len(train_scenes)} of "
                                              f"{len(train_scenes) + len(val_scenes)} scenes)",
                                              by_split["train"], len(train_scenes), drop_keys))
        for s in SPLITS:
            writers[s].close()
        elapsed = time.time() - t0
        if pair_cfg.image_size is not None:
            tw, th = pair_cfg.image_size
            for sw, sh in sorted(src_sizes):
                if sw * th != sh * tw:
                    hf, _ = effective_camera(cam["hfov_deg"], sw, sh, tw, th, pair_cfg.resize)
                    if pair_cfg.resize == "stretch":
                        warnings.append(
                            f"--image-size {tw}x{th} changes the {sw}x{sh} camera's aspect ratio "
                            f"({sw / sh:.2f} -> {tw / th:.2f}): --resize stretch squashes the image (pixels no "
                            f"longer square); pass --resize crop or --resize pad to keep its geometry")
                    cam.setdefault("stored", []).append(
                        {"src_size": f"{sw}x{sh}", "image_size": f"{tw}x{th}", "resize": pair_cfg.resize,
                         "hfov_deg": round(hf, 4),
                         "note": "HFOV across the stored image's width (crop narrows it, pad widens it)"})

        def report(**kw) -> dict:
            return dict(counts=counts, filter_order=list(pair_cfg.filter_order()), warnings=warnings, **kw)

        if dry_run:
            counts["by_split"] = by_split
            return make_card(
                "where2imagine-pairs-dry-run", config=config, input=input_info,
                splits={s: {"scenes": train_scenes if s == "train" else val_scenes,
                            "num_scenes": len(train_scenes if s == "train" else val_scenes),
                            "episodes": by_split[s]["episodes"], "pairs": counts["kept"][s]} for s in SPLITS},
                camera=cam, skipped=skipped, image_sizes=[f"{w}x{h}" for w, h in sorted(image_sizes)],
                **report(), note="dry run: nothing was written")

        from imaginenav_data import plots

        scatter_pts = np.array(scatter.items, np.float64).reshape(-1, 3)
        plots.plot_target_distribution(scatter_pts, tmp / "target_distribution.png", total=counts["kept_total"])
        if options.examples > 0:
            plots.plot_examples(examples.items, tmp / "examples.png", hfov_deg=cam.get("stored", [{}])[0].get(
                "hfov_deg", cam["hfov_deg"]),
                                camera_height=cam["height_m"])
        cam["pitched_pairs"] = pitched
        if pitched:
            cam["pitch_source"] = ("per frame, info.camera_pitch_deg (Habitat-Web LOOK_UP/LOOK_DOWN); "
                                   "examples.png draws each pair with its own pitch")
        counts["by_split"] = by_split
        splits = {}
        for s in SPLITS:
            has_data = options.format == "parquet" or writers[s].num_pairs > 0
            splits[s] = {
                "path": s if has_data else None,
                "scenes": train_scenes if s == "train" else val_scenes,
                "num_scenes": len(train_scenes if s == "train" else val_scenes),
                "episodes": by_split[s]["episodes"],
                "pairs": counts["kept"][s],
                "target_stats": stats[s].summary(("dx", "dy", "dtheta")),
            }
        card = make_card(
            "where2imagine-pairs",
            config=config,
            input=input_info,
            image_sizes=[f"{w}x{h}" for w, h in sorted(image_sizes)],
            format=options.format,
            counts=counts,
            filter_order=list(pair_cfg.filter_order()),
            warnings=warnings,
            splits=splits,
            target_stats={"split": "train", "units": ["m", "m", "rad"],
                          **stats["train"].summary(("dx", "dy", "dtheta"))},
            skipped=skipped,
            camera=cam,
            files={"card": "card.json", "target_distribution": "target_distribution.png",
                   "examples": "examples.png" if options.examples > 0 else None,
                   **{s: (f"{s}/pairs.parquet" if options.format == "parquet"
                          else (f"{s}/" if splits[s]["path"] else None)) for s in SPLITS}},
            timing={"seconds": round(elapsed, 3), "pairs_per_s": round(counts["kept_total"] / max(elapsed, 1e-9), 1),
                    "frames_per_s": round(counts["frames_read"] / max(elapsed, 1e-9), 1),
                    "total_seconds": round(time.time() - started, 3),
                    "note": "seconds / pairs_per_s / frames_per_s: the build loop only (read, filter, encode, write); "
                            "total_seconds adds listing, plots and the card"},
        )
        write_json(tmp / "card.json", card)
    return card
