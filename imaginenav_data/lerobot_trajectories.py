"""LeRobot v3.0 trajectory datasets (ours and foreign), written and read through lerobot's LeRobotDataset.

Our layout (``open_trajectory_writer(..., format="lerobot")``), a normal LeRobot v3.0 dataset root:

    observation.images.rgb    image (H, W, 3) uint8          (video with ``video=True``)
    observation.images.depth  image (H, W, 1) float32 metres, info {"is_depth_map": True}
    observation.state         float64 (3,) names [x, y, yaw]  floor-frame pose
    action                    int64 (1,)                      action code after the frame
    task                      goal text (schema.goal_text)
    meta/imaginenav.json               {"format": "imaginenav-trajectories-lerobot/1", "keys": {...}, "meta": {...}}
    meta/imaginenav_episodes.jsonl     one line per LeRobot episode_index: episode_id, scene_id,
                                       goal, success, info, num_frames
    card.json

Image mode is lossless (RGB and depth come back bit-exact); video mode is lossy (RGB through the
video codec, depth ~12-bit log-quantised by lerobot), so only image mode round-trips exactly.

Foreign datasets: any local LeRobot dataset with an RGB camera, a depth camera and a pose state;
see :class:`LeRobotKeys` for the key options. lerobot is imported lazily (it takes seconds).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imaginenav_data import poses as _poses
from imaginenav_data.errors import UserError, first_line
from imaginenav_data.schema import NUM_ACTIONS, Episode, TrajectoryError, goal_text

FORMAT_TAG = "imaginenav-trajectories-lerobot/1"
RGB_KEY = "observation.images.rgb"
DEPTH_KEY = "observation.images.depth"
POSE_KEY = "observation.state"
ACTION_KEY = "action"
META_FILE = "imaginenav.json"
EPISODES_FILE = "imaginenav_episodes.jsonl"
DEFAULT_REPO_ID = "imaginenav/trajectories"
POSE_LAYOUTS = ("xy_yaw", "habitat", "xyz_quat_zup")
POSE_LAYOUT_HELP = ("xy_yaw (x, y, yaw: floor frame, z up), habitat (x, y, z, qx, qy, qz, qw: Habitat frame, y up), "
                    "xyz_quat_zup (x, y, z, qx, qy, qz, qw: z up, ROS REP-103)")
# columns lerobot adds to every dataset (not features a user can pick with --rgb-key etc.)
LEROBOT_INTERNAL_FEATURES = frozenset({"index", "timestamp", "frame_index", "episode_index", "task_index"})


# ------------------------------------------------------------------------------ lerobot import


def import_lerobot():
    """Import ``LeRobotDataset`` with the hub switched off and the datasets cache kept out of $HOME.

    ``HF_HUB_OFFLINE`` defaults to 1 (we only ever read local folders) and ``HF_DATASETS_CACHE``,
    when unset, points to a temporary folder of this process (datasets copies parquet files
    into it as Arrow); both must be set before ``datasets``/``huggingface_hub`` are imported.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if "HF_DATASETS_CACHE" not in os.environ:
        os.environ["HF_DATASETS_CACHE"] = tempfile.mkdtemp(prefix="imaginenav-hfds-")
        import atexit
        import shutil

        atexit.register(shutil.rmtree, os.environ["HF_DATASETS_CACHE"], True)
    # torchcodec without FFmpeg's shared libraries logs a long traceback, then falls back to PyAV.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import datasets

    datasets.disable_progress_bars()  # save_episode() would print a "Map" bar per episode
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset


def is_lerobot_root(path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def open_lerobot(root, *, depth_output_unit: str = "m"):
    """Open a local LeRobot dataset read-only (``root=``, no hub).

    Before lerobot sees the folder, :func:`check_lerobot_files` names a corrupt file or a
    feature that ``meta/info.json`` and the data files disagree on; lerobot's (and ``datasets``')
    own log lines are silenced while it opens, so a failure is one line.
    """
    root = Path(root)
    if not is_lerobot_root(root):
        raise UserError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    check_lerobot_files(root)
    LeRobotDataset = import_lerobot()
    try:
        with quiet_datasets_logging():
            return LeRobotDataset(repo_id=f"local/{root.name}", root=root, depth_output_unit=depth_output_unit)
    except Exception as exc:  # noqa: BLE001 - lerobot raises many types for broken folders
        cause = exc.__cause__ or exc.__context__
        detail = first_line(exc) + (f": {first_line(cause)}" if cause is not None else "")
        raise UserError(f"{root}: cannot open as a LeRobot dataset ({detail})") from None


@contextlib.contextmanager
def quiet_datasets_logging():
    """Silence the ``datasets`` library's logger (it logs multi-line cast errors before raising)."""
    logger = logging.getLogger("datasets")
    old = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        logger.setLevel(old)


def _parquet_schema(file: Path, what: str):
    import pyarrow.parquet as pq

    try:
        return pq.read_schema(str(file))
    except Exception:  # noqa: BLE001 - ArrowInvalid, OSError, ...
        raise UserError(f"{file}: corrupt or truncated parquet file ({what} of a LeRobot dataset)") from None


def check_lerobot_files(root) -> dict:
    """Check a LeRobot v3 root before lerobot loads it; returns ``info.json``.

    Names the file on: unreadable ``meta/info.json`` or one without ``features``; a corrupt or
    truncated parquet file (data, episodes, tasks); a data file whose columns differ from the
    non-video features declared in ``info.json``.
    """
    root = Path(root)
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{info_path}: unreadable LeRobot info ({first_line(exc)})") from None
    features = info.get("features") if isinstance(info, dict) else None
    if not isinstance(features, dict) or not features:
        raise UserError(f"{info_path}: no 'features' in the LeRobot info")
    declared = {k for k, ft in features.items() if not (isinstance(ft, dict) and ft.get("dtype") == "video")}
    for file in sorted((root / "meta").glob("episodes/**/*.parquet")) + sorted((root / "meta").glob("tasks*.parquet")):
        _parquet_schema(file, "metadata")
    data_files = sorted((root / "data").glob("**/*.parquet"))
    for file in data_files:
        cols = set(_parquet_schema(file, "data file").names)
        extra, missing = sorted(cols - declared), sorted(declared - cols)
        if extra:
            raise UserError(
                f"{info_path}: does not declare {', '.join(map(repr, extra))}, a column of {file} "
                f"(info.json features and the data files disagree)"
            )
        if missing:
            raise UserError(
                f"{file}: lacks {', '.join(map(repr, missing))}, declared in {info_path} "
                f"(info.json features and the data files disagree)"
            )
    return info


def canonicalise_lerobot_files(root) -> None:
    """Make a finished LeRobot dataset's bytes depend only on its content.

    lerobot 0.6 writes two things that vary from run to run: each data parquet file's schema
    metadata carries the Hugging Face ``datasets`` fingerprint of the first episode's table, a
    hash that includes the temporary image paths (a random folder name) of the writer; and
    ``meta/stats.json`` lists features in the order of a Python ``set`` (PYTHONHASHSEED). Here
    the fingerprint is dropped from the data files (``datasets`` computes one itself when it
    loads them; the features stay) and ``stats.json`` is rewritten with sorted keys. Row groups
    and lerobot's writer settings (snappy, dictionaries) are kept.
    """
    import pyarrow.parquet as pq

    root = Path(root)
    for file in sorted((root / "data").glob("**/*.parquet")):
        pf = pq.ParquetFile(str(file))
        md = dict(pf.schema_arrow.metadata or {})
        md.pop(b"ARROW:schema", None)
        hf = md.get(b"huggingface")
        if hf is None:
            continue
        meta = json.loads(hf)
        if "fingerprint" not in meta:
            continue
        meta.pop("fingerprint")
        md[b"huggingface"] = json.dumps(meta).encode()
        schema = pf.schema_arrow.with_metadata(md)
        tmp = file.with_name(f".{file.name}.canonical")
        with pq.ParquetWriter(str(tmp), schema, compression="snappy", use_dictionary=True) as w:
            for i in range(pf.num_row_groups):
                t = pf.read_row_group(i)
                w.write_table(t.replace_schema_metadata(md), row_group_size=max(t.num_rows, 1))
        os.replace(tmp, file)
    stats = root / "meta" / "stats.json"
    if stats.is_file():
        data = json.loads(stats.read_text(encoding="utf-8"))
        stats.write_text(json.dumps(data, indent=4, ensure_ascii=False, sort_keys=True), encoding="utf-8")


# ------------------------------------------------------------------------------------- writing


def trajectory_features(height: int, width: int, video: bool) -> dict:
    kind = "video" if video else "image"
    return {
        RGB_KEY: {"dtype": kind, "shape": (height, width, 3), "names": ["height", "width", "channels"]},
        DEPTH_KEY: {
            "dtype": kind,
            "shape": (height, width, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        },
        POSE_KEY: {"dtype": "float64", "shape": (3,), "names": ["x", "y", "yaw"]},
        ACTION_KEY: {"dtype": "int64", "shape": (1,), "names": ["action"]},
    }


class LeRobotTrajectoryWriter:
    """Write :class:`Episode` objects into a new LeRobot dataset at ``root`` (which must not exist)."""

    def __init__(self, root, *, fps: int = 10, video: bool = False, meta: dict | None = None, repo_id=None):
        self.root = Path(root)
        self.fps = int(fps)
        self.video = bool(video)
        self.meta = dict(meta or {})
        self.repo_id = repo_id or self.meta.get("repo_id") or DEFAULT_REPO_ID
        self._ds = None
        self._size: tuple[int, int] | None = None
        self._episodes: list[dict] = []
        self.num_frames = 0

    def _create(self, h: int, w: int):
        LeRobotDataset = import_lerobot()
        self._ds = LeRobotDataset.create(
            repo_id=self.repo_id,
            fps=self.fps,
            features=trajectory_features(h, w, self.video),
            root=self.root,
            use_videos=self.video,
        )
        self._size = (h, w)

    def write(self, episode: Episode) -> None:
        episode.validate(source=str(self.root))
        h, w = (int(s) for s in episode.rgb.shape[1:3])
        if self._ds is None:
            self._create(h, w)
        elif (h, w) != self._size:
            raise TrajectoryError(
                f"{self.root}: episode {episode.episode_id!r}: image size {w}x{h} differs from the "
                f"dataset's {self._size[1]}x{self._size[0]} (a LeRobot dataset has one size per camera)"
            )
        task = goal_text(episode.goal) if episode.goal else "navigate"
        pose = np.asarray(episode.pose, np.float64)
        for t in range(episode.num_frames):
            self._ds.add_frame(
                {
                    RGB_KEY: episode.rgb[t],
                    DEPTH_KEY: episode.depth[t][:, :, None].astype(np.float32, copy=False),
                    POSE_KEY: pose[t],
                    ACTION_KEY: np.array([int(episode.action[t])], np.int64),
                    "task": task,
                }
            )
        # serial encoding: a process pool forked from this (multi-threaded) process can deadlock
        self._ds.save_episode(parallel_encoding=False)
        self._episodes.append(
            {
                "episode_index": len(self._episodes),
                "episode_id": episode.episode_id,
                "scene_id": episode.scene_id,
                "num_frames": episode.num_frames,
                "goal": episode.goal,
                "success": bool(episode.success),
                "info": episode.info,
            }
        )
        self.num_frames += episode.num_frames

    @property
    def episodes(self) -> list[dict]:
        return list(self._episodes)

    def close(self) -> None:
        if self._ds is None:
            raise UserError(f"{self.root}: no episodes were written (a LeRobot dataset needs at least one)")
        self._ds.finalize()
        _remove_empty_dirs(self.root / "images")
        canonicalise_lerobot_files(self.root)
        write_sidecars(self.root, FORMAT_TAG, self._episodes, keys={"rgb": RGB_KEY, "depth": DEPTH_KEY,
                       "pose": POSE_KEY, "pose_layout": "xy_yaw", "action": ACTION_KEY}, meta=self.meta)

    def abort(self) -> None:
        """Close lerobot's writer now (before the caller deletes the folder), so that its
        ``__del__`` safety net does not write into a deleted folder later."""
        if self._ds is None:
            return
        with contextlib.suppress(Exception):
            if self._ds.has_pending_frames():
                self._ds.clear_episode_buffer()
        with contextlib.suppress(Exception):
            self._ds.finalize()


def write_sidecars(root, tag: str, episodes: list[dict], *, keys: dict, meta: dict) -> None:
    meta_dir = Path(root) / "meta"
    meta_dir.mkdir(parents=True, exist_ok=True)
    (meta_dir / META_FILE).write_text(
        json.dumps({"format": tag, "keys": keys, "meta": meta}, indent=2, sort_keys=True, default=str) + "\n"
    )
    with open(meta_dir / EPISODES_FILE, "w") as f:
        for ep in episodes:
            f.write(json.dumps(ep, sort_keys=True) + "\n")


def _remove_empty_dirs(path: Path) -> None:
    if not path.is_dir():
        return
    for sub in sorted(path.rglob("*"), key=lambda p: len(p.parts), reverse=True):
        if sub.is_dir() and not any(sub.iterdir()):
            sub.rmdir()
    if not any(path.iterdir()):
        path.rmdir()


# ------------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class LeRobotKeys:
    """How to find an RGB-D + pose trajectory in a LeRobot dataset.

    rgb_key      camera feature with RGB frames (default: ours, else ``observation.images.rgb``,
                 else the first camera that is not a depth map)
    depth_key    depth feature (default: ours, else the first feature flagged ``is_depth_map``,
                 else the first camera whose name contains "depth"); a declared depth map is read
                 in metres by lerobot; any other feature is read raw and scaled by ``depth_unit``
    pose_key     state feature (default: ours, else ``observation.state``)
    pose_layout  ``xy_yaw``: state[0:3] = x, y, yaw (floor frame, radians);
                 ``habitat``: state[0:7] = x, y, z, qx, qy, qz, qw (Habitat frame, y up);
                 None (default): our own datasets' recorded layout, else ``habitat`` when the
                 state's names are x, y, z, qx, qy, qz, qw, else ``xy_yaw``. An explicit layout
                 that contradicts our recorded one, or that the state is too short for, is an error
    depth_unit   ``m`` or ``mm``: unit of a depth feature that is not a declared depth map
    scene_key    per-frame feature holding the scene id (its value at the episode's first frame);
                 default: our sidecar, else ``episode_<index>`` (then each episode is its own scene)
    pose_index   where the layout's values sit in the state: xy_yaw ``(x, y, yaw)`` indices
                 (default: by the state's names x/y/yaw|theta|heading, else 0, 1, 2); the
                 quaternion layouts ``(start,)`` (default 0)
    yaw_unit     xy_yaw only: ``rad`` (default) or ``deg``
    action_key   discrete action feature (default ``action`` when it holds integer codes 0..5;
                 otherwise actions are filled with STOP and info["action_source"] = "unavailable")
    """

    rgb_key: str | None = None
    depth_key: str | None = None
    pose_key: str | None = None
    pose_layout: str | None = None
    depth_unit: str = "m"
    scene_key: str | None = None
    action_key: str | None = None
    pose_index: tuple[int, ...] | None = None  # xy_yaw: (x, y, yaw) indices; quaternion layouts: (start,)
    yaw_unit: str = "rad"  # xy_yaw only: rad | deg


@dataclass(frozen=True)
class ResolvedKeys:
    rgb: str
    depth: str
    depth_is_map: bool
    pose: str
    pose_layout: str
    pose_index: tuple[int, ...]
    yaw_unit: str
    layout_source: str
    depth_scale: float
    scene: str | None
    action: str | None
    ours: bool


def read_sidecar(root) -> tuple[dict | None, list[dict] | None]:
    meta_dir = Path(root) / "meta"
    mf, ef = meta_dir / META_FILE, meta_dir / EPISODES_FILE
    meta = json.loads(mf.read_text()) if mf.is_file() else None
    eps = None
    if ef.is_file():
        eps = []
        for lineno, line in enumerate(ef.read_text().splitlines(), 1):
            if line.strip():
                try:
                    eps.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise TrajectoryError(f"{ef}: line {lineno}: invalid JSON ({exc})") from None
    return meta, eps


def resolve_keys(root, features: dict, depth_keys: list[str], camera_keys: list[str],
                 keys: LeRobotKeys) -> ResolvedKeys:
    root = Path(root)
    meta, _ = read_sidecar(root)
    ours = bool(meta and str(meta.get("format", "")).startswith("imaginenav-trajectories-lerobot/"))
    our_keys = (meta or {}).get("keys", {}) if ours else {}
    # lerobot's own bookkeeping columns are no choice for a user: list only the dataset's features
    available = ", ".join(sorted(k for k in features if k not in LEROBOT_INTERNAL_FEATURES)) or "(none)"

    def need(key: str, what: str, option: str) -> str:
        if key not in features:
            raise TrajectoryError(f"{root}: missing key {key!r} ({what}; pass {option}); available: {available}")
        return key

    if keys.pose_layout is not None and keys.pose_layout not in POSE_LAYOUTS:
        raise UserError(f"unknown --pose-layout {keys.pose_layout!r} (layouts: {POSE_LAYOUT_HELP})")
    if keys.yaw_unit not in ("rad", "deg"):
        raise UserError(f"unknown --yaw-unit {keys.yaw_unit!r} (choose rad or deg)")
    if keys.depth_unit not in ("m", "mm"):
        raise UserError(f"unknown --depth-unit {keys.depth_unit!r} (choose m or mm)")

    rgb = keys.rgb_key or our_keys.get("rgb")
    if rgb is None:
        if RGB_KEY in features:
            rgb = RGB_KEY
        else:
            cands = [k for k in camera_keys if k not in depth_keys and "depth" not in k.lower()]
            if not cands:
                raise TrajectoryError(f"{root}: no RGB camera found (pass --rgb-key); available: {available}")
            rgb = cands[0]
    need(rgb, "RGB camera", "--rgb-key")

    depth = keys.depth_key or our_keys.get("depth")
    if depth is None:
        if depth_keys:
            depth = depth_keys[0]
        else:
            cands = [k for k in features if "depth" in k.lower()]
            if not cands:
                raise TrajectoryError(f"{root}: no depth camera found (pass --depth-key); available: {available}")
            depth = cands[0]
    need(depth, "depth camera", "--depth-key")
    dshape = tuple(features[depth].get("shape") or ())
    if (depth not in depth_keys and len(dshape) == 3
            and 3 in (dshape[0], dshape[-1]) and 1 not in (dshape[0], dshape[-1])):
        depth_cands = list(depth_keys) or [k for k in camera_keys if k != rgb and "depth" in k.lower()]
        raise UserError(
            f"{root}: {'--depth-key' if keys.depth_key else 'the depth camera'} {depth!r} is an RGB camera "
            f"(shape {list(dshape)}, 3 channels), not a depth map"
            + (f"; depth maps: {', '.join(depth_cands)}" if depth_cands else "")
        )
    rgb_opt = "--rgb-key" if keys.rgb_key else "the RGB camera"
    if rgb == depth or rgb in depth_keys:
        why = "the depth key" if rgb == depth and rgb not in depth_keys else "declared a depth map (info.is_depth_map)"
        rgb_cands = [k for k in camera_keys if k not in depth_keys and k != depth]
        raise UserError(
            f"{root}: {rgb_opt} {rgb!r} is {why}, not an RGB camera"
            + (f"; RGB cameras: {', '.join(rgb_cands)}" if rgb_cands else "; this dataset has no other camera")
        )

    pose = keys.pose_key or our_keys.get("pose") or POSE_KEY
    need(pose, "pose/odometry state", "--pose-key")
    layout, index, layout_source = _pose_layout(
        root, pose, features[pose], keys.pose_layout,
        our_keys.get("pose_layout", "xy_yaw") if ours and pose == our_keys.get("pose", POSE_KEY) else None,
        keys.pose_index, keys.yaw_unit)

    if keys.scene_key is not None:
        need(keys.scene_key, "scene id", "--scene-key")

    action = keys.action_key
    if action is not None:
        need(action, "discrete action", "--action-key")
        if not _is_discrete(features[action]):
            raise TrajectoryError(f"{root}: action key {action!r} is not a discrete (integer) feature")
    elif ACTION_KEY in features and _is_discrete(features[ACTION_KEY]):
        action = ACTION_KEY

    return ResolvedKeys(
        rgb=rgb,
        depth=depth,
        depth_is_map=depth in depth_keys,
        pose=pose,
        pose_layout=layout,
        pose_index=index,
        yaw_unit=keys.yaw_unit,
        layout_source=layout_source,
        depth_scale=0.001 if (keys.depth_unit == "mm" and depth not in depth_keys) else 1.0,
        scene=keys.scene_key,
        action=action,
        ours=ours,
    )


HABITAT_STATE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
LAYOUT_SIZES = {"xy_yaw": 3, "habitat": 7}


YAW_NAMES = ("yaw", "theta", "heading")


def _pose_layout(root: Path, key: str, feature: dict, asked: str | None, own: str | None,
                 index: tuple[int, ...] | None = None, yaw_unit: str = "rad") -> tuple[str, tuple[int, ...], str]:
    """(layout, indices, how it was chosen) for state feature ``key``.

    ``asked``: ``--pose-layout`` (None = not given). ``own``: the layout our own sidecar records
    for this key (None for foreign data). Our own layout wins over the default and must not be
    contradicted; a foreign state whose names are ``x, y, z, qx, qy, qz, qw`` defaults to
    ``habitat`` (the reader switches to ``xyz_quat_zup`` when the data are level only as z-up,
    see :meth:`LeRobotSource._check_zup`). ``index``: ``--pose-index``. The state must hold
    every index the layout reads.
    """
    shape = tuple(feature.get("shape") or ())
    dim = int(np.prod(shape)) if shape else 1
    names = feature.get("names")
    names = [str(n) for n in names] if isinstance(names, (list, tuple)) else []
    side = root / "meta" / META_FILE
    if own is not None:
        if asked is not None and asked != own:
            raise UserError(
                f"{root}: --pose-layout {asked} conflicts with this dataset's own layout {own!r} of {key!r} "
                f"(recorded in {side}); leave --pose-layout out"
            )
        layout, source = own, f"recorded in {side}"
    elif asked is not None:
        layout, source = asked, "--pose-layout"
        if layout == "xy_yaw" and tuple(names[:7]) == HABITAT_STATE_NAMES and index is None:
            raise UserError(
                f"{root}: --pose-layout xy_yaw does not fit {key!r}: its names are {', '.join(names[:7])} "
                f"(a position + quaternion; use --pose-layout habitat, or xyz_quat_zup for a z-up ROS pose)"
            )
    else:
        if tuple(names[:7]) == HABITAT_STATE_NAMES:
            layout, source = "habitat", f"default: {key!r} is named x, y, z, qx, qy, qz, qw"
        else:
            layout, source = "xy_yaw", "default"
    if yaw_unit != "rad" and layout != "xy_yaw":
        raise UserError(f"{root}: --yaw-unit applies to --pose-layout xy_yaw, not {layout}")
    low = [n.lower() for n in names]
    if layout == "xy_yaw":
        if index is None:
            yaw_i = next((low.index(n) for n in YAW_NAMES if n in low), None)
            if "x" in low and "y" in low and yaw_i is not None:
                index = (low.index("x"), low.index("y"), yaw_i)
                if index != (0, 1, 2):
                    source += f"; indices {index} from the state's names"
            else:
                index = (0, 1, 2)
        elif len(index) != 3:
            raise UserError(f"--pose-index: xy_yaw needs 3 indices X,Y,YAW, got {','.join(map(str, index))}")
        what = "x, y, yaw"
    else:
        if index is None:
            index = (0,)
        elif len(index) != 1:
            raise UserError(f"--pose-index: {layout} needs one start index (x, y, z, qx, qy, qz, qw follow it), "
                            f"got {','.join(map(str, index))}")
        what = "x, y, z, qx, qy, qz, qw"
    index = tuple(int(i) for i in index)
    need = max(index) + 1 if layout == "xy_yaw" else index[0] + 7
    if min(index) < 0 or dim < need:
        how = f"--pose-layout {layout}" if asked is not None else f"pose layout {layout!r}"
        at = f" at {','.join(map(str, index))}" if index not in ((0, 1, 2), (0,)) else ""
        raise TrajectoryError(
            f"{root}: pose key {key!r} has {dim} values, {how} needs {need} ({what}{at}); layouts: {POSE_LAYOUT_HELP}"
        )
    return layout, index, source


def state_to_floor(state: np.ndarray, keys: "ResolvedKeys", where: str) -> np.ndarray:
    """Per-frame state rows ``(n, D)`` → floor poses ``(n, 3)`` under the resolved layout."""
    if keys.pose_layout == "xy_yaw":
        ix, iy, iyaw = keys.pose_index
        yaw = state[:, iyaw]
        if keys.yaw_unit == "deg":
            yaw = np.radians(yaw)
        return np.column_stack([state[:, ix], state[:, iy], yaw])
    i0 = keys.pose_index[0]
    pos, quat = state[:, i0:i0 + 3], state[:, i0 + 3:i0 + 7]
    bad_pos = ~np.isfinite(pos).all(axis=1)
    if bad_pos.any():
        raise TrajectoryError(f"{where}, frame {int(np.argmax(bad_pos))}: pose is NaN or infinite")
    if keys.pose_layout == "xyz_quat_zup":
        problem = _poses.zup_rotation_problem(quat)
        if problem is not None:
            raise TrajectoryError(f"{where}, frame {problem[0]}: {keys.pose} {problem[1]} "
                                  f"(--pose-layout xyz_quat_zup; layouts: {POSE_LAYOUT_HELP})")
        return np.column_stack([pos[:, 0], pos[:, 1], _poses.zup_quaternion_to_yaw(quat)])
    problem = _poses.habitat_rotation_problem(quat)
    if problem is not None:
        hint = ""
        if _poses.zup_rotation_problem(quat) is None:
            hint = "; it is level as a z-up (ROS REP-103) pose: pass --pose-layout xyz_quat_zup"
        raise TrajectoryError(f"{where}, frame {problem[0]}: {keys.pose} {problem[1]} "
                              f"(read as --pose-layout habitat{hint}; layouts: {POSE_LAYOUT_HELP})")
    return _poses.habitat_to_floor(pos, quat)


def _is_discrete(ft: dict) -> bool:
    shape = tuple(ft.get("shape") or ())
    return str(ft.get("dtype", "")).startswith(("int", "uint")) and int(np.prod(shape) if shape else 1) == 1


class LeRobotSource:
    """A LeRobot dataset opened for reading episodes one at a time (memory flat in episodes)."""

    def __init__(self, root, keys: LeRobotKeys = LeRobotKeys()):
        self.root = Path(root)
        self.ds = open_lerobot(self.root, depth_output_unit="m")
        meta = self.ds.meta
        self.keys = resolve_keys(self.root, meta.features, list(meta.depth_keys), list(meta.camera_keys), keys)
        _, self.sidecar = read_sidecar(self.root)
        self._numeric = None
        if keys.pose_layout is None and self.keys.pose_layout == "habitat" and not self.keys.ours:
            self._check_zup()
        self.total_episodes = int(meta.total_episodes)
        if self.keys.ours and self.sidecar is not None and len(self.sidecar) != self.total_episodes:
            raise TrajectoryError(
                f"{self.root / 'meta' / EPISODES_FILE}: lists {len(self.sidecar)} episodes, "
                f"the dataset has {self.total_episodes}"
            )

    def _check_zup(self) -> None:
        """A state named x, y, z, qx, qy, qz, qw defaults to Habitat's y-up frame; when its first
        rotation is tilted as a Habitat rotation but level as a z-up one, it is a z-up (ROS) pose."""
        import dataclasses

        if int(self.ds.meta.total_frames) == 0:
            return
        n = min(int(self.ds.meta.total_frames), 2000)
        rows = self._columns(0, n, [self.keys.pose])[self.keys.pose]
        i0 = self.keys.pose_index[0]
        quat = np.asarray([np.asarray(r, np.float64).reshape(-1)[i0 + 3:i0 + 7] for r in rows], np.float64)
        if (quat.shape[1:] == (4,) and _poses.habitat_rotation_problem(quat) is not None
                and _poses.zup_rotation_problem(quat) is None):
            self.keys = dataclasses.replace(
                self.keys, pose_layout="xyz_quat_zup",
                layout_source=f"default: {self.keys.pose!r} is named x, y, z, qx, qy, qz, qw and its first rotations "
                              f"are level only as z-up (ROS REP-103)")

    def _episode_row(self, i: int) -> dict:
        return self.ds.meta.episodes[int(i)]

    def _columns(self, a: int, b: int, cols: list[str]) -> dict:
        """Rows ``a:b`` of some numeric columns as Python lists (no image is decoded)."""
        if self._numeric is None:
            self._numeric = {}
        key = tuple(cols)
        if key not in self._numeric:
            self._numeric[key] = self.ds.hf_dataset.with_format(None).select_columns(cols)
        return self._numeric[key][a:b]

    def list_episodes(self) -> list[dict]:
        out = []
        for i in range(self.total_episodes):
            row = self._episode_row(i)
            a, b = int(row["dataset_from_index"]), int(row["dataset_to_index"])
            side = self.sidecar[i] if (self.keys.ours and self.sidecar) else None
            tasks = row.get("tasks") or []
            if side is not None:
                eid, scene = str(side["episode_id"]), str(side["scene_id"])
                goal, success, info = side.get("goal") or {}, bool(side.get("success", False)), side.get("info") or {}
            else:
                eid = f"episode_{i}"
                goal = {"type": "task", "text": str(tasks[0])} if tasks else {}
                success, info = False, {"lerobot_episode_index": i}
                scene = f"episode_{i}"
            if self.keys.scene is not None:
                vals = self._columns(a, min(b, a + 1), [self.keys.scene])[self.keys.scene]
                scene = _scalar_str(vals[0]) if vals else scene
            out.append(
                dict(
                    episode_index=i,
                    episode_id=eid,
                    scene_id=scene,
                    num_frames=b - a,
                    goal=goal,
                    success=success,
                    info=info,
                    from_index=a,
                    to_index=b,
                )
            )
        return out

    def read_episode(self, ep: dict) -> Episode:
        root = self.root
        a, b = int(ep["from_index"]), int(ep["to_index"])
        where = f"{root}: episode {ep['episode_id']!r}"
        n = b - a
        if n <= 0:
            raise TrajectoryError(f"{where}: empty episode (0 frames)")
        k = self.keys
        cols = ["frame_index", "episode_index", k.pose] + ([k.action] if k.action else [])
        num = self._columns(a, b, cols)
        if len(num["frame_index"]) != n:
            raise TrajectoryError(f"{where}: mismatched lengths: {len(num['frame_index'])} rows, episode says {n}")
        fidx = np.asarray(num["frame_index"], np.int64)
        bad = np.nonzero(fidx != np.arange(n))[0]
        if bad.size:
            t = int(bad[0])
            raise TrajectoryError(
                f"{where}, frame {t}: non-monotonic frame indices (found frame_index {int(fidx[t])}, expected {t})"
            )
        state = np.asarray([np.asarray(s, np.float64).reshape(-1) for s in num[k.pose]], np.float64)
        pose = state_to_floor(state, k, where)
        badp = ~np.isfinite(pose).all(axis=1)
        if badp.any():
            raise TrajectoryError(f"{where}, frame {int(np.argmax(badp))}: pose is NaN or infinite")
        info = dict(ep.get("info") or {})
        if k.action:
            action = np.asarray([int(np.asarray(v).reshape(-1)[0]) for v in num[k.action]], np.int64)
            badact = (action < 0) | (action >= NUM_ACTIONS)
            if badact.any():
                t = int(np.argmax(badact))
                raise TrajectoryError(f"{where}, frame {t}: unknown action code {int(action[t])}")
        else:
            action = np.zeros(n, np.int64)
            info["action_source"] = "unavailable"
        rgb = None
        depth = None
        with _torch_threads(1):
            rgb, depth = self._read_frames(a, n, where)
        episode = Episode(
            episode_id=str(ep["episode_id"]),
            scene_id=str(ep["scene_id"]),
            rgb=rgb,
            depth=depth,
            pose=pose,
            action=action,
            goal=dict(ep.get("goal") or {}),
            success=bool(ep.get("success", False)),
            info=info,
        )
        return episode.validate(source=str(root))

    def _read_frames(self, a: int, n: int, where: str):
        k = self.keys
        rgb = depth = None
        for t in range(n):
            try:
                item = self.ds[a + t]
            except Exception as exc:  # noqa: BLE001 - decoding errors of any kind
                raise TrajectoryError(f"{where}, frame {t}: unreadable frame ({first_line(exc)})") from None
            img = _to_rgb_uint8(item[k.rgb], f"{where}, frame {t}")
            dep = _to_depth(item[k.depth], f"{where}, frame {t}") * np.float32(k.depth_scale)
            if rgb is None:
                rgb = np.empty((n, *img.shape), np.uint8)
                depth = np.empty((n, *dep.shape), np.float32)
            if img.shape != rgb.shape[1:] or dep.shape != depth.shape[1:]:
                raise TrajectoryError(f"{where}, frame {t}: image size changes within the episode")
            rgb[t] = img
            depth[t] = dep
        return rgb, depth


@contextlib.contextmanager
def _torch_threads(n: int):
    """Decode frames with ``n`` torch threads (lerobot's per-frame tensor ops on small images run
    an order of magnitude slower with a multi-threaded pool here); restores the setting."""
    import torch

    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if old != n:
            torch.set_num_threads(old)


def _scalar_str(v) -> str:
    a = np.asarray(v)
    if a.size == 1:
        v = a.reshape(-1)[0].item() if a.dtype != object else a.reshape(-1)[0]
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    return str(v)


def _to_rgb_uint8(x, where: str) -> np.ndarray:
    """A camera frame from LeRobotDataset (torch CHW float in [0, 1] or uint8) → uint8 HWC."""
    is_tensor = hasattr(x, "permute")
    a = x.numpy() if is_tensor else np.asarray(x)
    if a.ndim != 3:
        raise TrajectoryError(f"{where}: RGB frame has shape {a.shape}, expected 3 dimensions")
    if is_tensor:
        a = np.moveaxis(a, 0, -1)  # lerobot returns channel-first tensors
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    if a.shape[-1] not in (3, 4):
        raise TrajectoryError(f"{where}: RGB frame has {a.shape[-1]} channels")
    a = a[..., :3]
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def _to_depth(x, where: str) -> np.ndarray:
    a = x.numpy() if hasattr(x, "numpy") else np.asarray(x)
    a = np.asarray(a, np.float32)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    elif a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise TrajectoryError(f"{where}: depth frame has shape {a.shape}, expected (H, W)")
    return np.ascontiguousarray(a)
