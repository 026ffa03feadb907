"""Our parquet trajectory format: one row per frame, one row group per episode, metadata in the footer.

File ``trajectories.parquet`` (a folder may hold several such files; they are read in name order):

    column          type     meaning
    episode_index   int32    position of the episode in this file (= its row group)
    episode_id      string   Episode.episode_id
    scene_id        string   Episode.scene_id
    frame_index     int32    0, 1, ... within the episode (checked on read)
    rgb             binary   PNG, 8-bit RGB
    depth           binary   float32 little-endian metres, row-major (H, W)  ("float32-le")
    height, width   int32    image size of this frame
    x, y, yaw       float64  pose in the floor frame (metres, radians)
    action          int8     action code taken after the frame (imaginenav_data.schema)

Footer key-value metadata (read without touching the data pages, so listing is cheap):

    imaginenav.format    "imaginenav-trajectories-parquet/1"
    imaginenav.episodes  JSON list, one object per row group: episode_index, episode_id,
                         scene_id, num_frames, height, width, goal, success, info
    imaginenav.meta      JSON object given to the writer (fps, demonstrator, ...)
    imaginenav.depth     "float32-le"
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from imaginenav_data import encoding
from imaginenav_data.errors import UserError, first_line
from imaginenav_data.schema import Episode, TrajectoryError

FORMAT_TAG = "imaginenav-trajectories-parquet/1"
FILE_NAME = "trajectories.parquet"
KEY_FORMAT = b"imaginenav.format"
KEY_EPISODES = b"imaginenav.episodes"
KEY_META = b"imaginenav.meta"
KEY_DEPTH = b"imaginenav.depth"

SCHEMA = pa.schema(
    [
        ("episode_index", pa.int32()),
        ("episode_id", pa.string()),
        ("scene_id", pa.string()),
        ("frame_index", pa.int32()),
        ("rgb", pa.binary()),
        ("depth", pa.binary()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("yaw", pa.float64()),
        ("action", pa.int8()),
    ]
)
REQUIRED_COLUMNS = tuple(SCHEMA.names)
# Fixed writer settings: same input -> same bytes.
COMPRESSION = {name: ("NONE" if name == "rgb" else "ZSTD") for name in SCHEMA.names}
WRITER_OPTIONS = dict(
    compression=COMPRESSION,
    compression_level=None,
    use_dictionary=["episode_id", "scene_id"],
    write_statistics=["episode_index", "frame_index", "height", "width", "action"],
    version="2.6",
)


class ParquetTrajectoryWriter:
    """Append :class:`Episode` objects to ``path`` (one row group each); ``close()`` writes the footer."""

    def __init__(self, path, meta: dict | None = None, png_level: int = encoding.PNG_LEVEL):
        self.path = Path(path)
        self.meta = dict(meta or {})
        self.png_level = png_level
        self._writer = pq.ParquetWriter(str(self.path), SCHEMA, **WRITER_OPTIONS)
        self._episodes: list[dict] = []
        self.num_frames = 0

    def write(self, episode: Episode) -> None:
        episode.validate(source=str(self.path))
        n = episode.num_frames
        h, w = episode.rgb.shape[1:3]
        idx = len(self._episodes)
        enc = episode.encoded
        if enc and enc.get("png_level") == self.png_level and len(enc["rgb"]) == len(enc["depth"]) == n:
            rgb, depth = enc["rgb"], enc["depth"]  # encoded in a worker by encoding.pre_encode
        else:
            rgb = [encoding.encode_png_rgb(episode.rgb[t], self.png_level) for t in range(n)]
            depth = [encoding.encode_depth(episode.depth[t]) for t in range(n)]
        pose = np.asarray(episode.pose, dtype=np.float64)
        table = pa.table(
            {
                "episode_index": pa.array(np.full(n, idx, np.int32)),
                "episode_id": pa.array([episode.episode_id] * n, pa.string()),
                "scene_id": pa.array([episode.scene_id] * n, pa.string()),
                "frame_index": pa.array(np.arange(n, dtype=np.int32)),
                "rgb": pa.array(rgb, pa.binary()),
                "depth": pa.array(depth, pa.binary()),
                "height": pa.array(np.full(n, h, np.int32)),
                "width": pa.array(np.full(n, w, np.int32)),
                "x": pa.array(pose[:, 0]),
                "y": pa.array(pose[:, 1]),
                "yaw": pa.array(pose[:, 2]),
                "action": pa.array(np.asarray(episode.action).astype(np.int8)),
            },
            schema=SCHEMA,
        )
        self._writer.write_table(table, row_group_size=n)
        self._episodes.append(
            {
                "episode_index": idx,
                "episode_id": episode.episode_id,
                "scene_id": episode.scene_id,
                "num_frames": n,
                "height": int(h),
                "width": int(w),
                "goal": episode.goal,
                "success": bool(episode.success),
                "info": episode.info,
            }
        )
        self.num_frames += n

    @property
    def episodes(self) -> list[dict]:
        return list(self._episodes)

    def close(self) -> None:
        if self._writer is None:
            return
        self._writer.add_key_value_metadata(
            {
                KEY_FORMAT: FORMAT_TAG.encode(),
                KEY_EPISODES: json.dumps(self._episodes, sort_keys=True).encode(),
                KEY_META: json.dumps(self.meta, sort_keys=True, default=str).encode(),
                KEY_DEPTH: encoding.DEPTH_ENCODING.encode(),
            }
        )
        self._writer.close()
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            finally:
                self._writer = None


# ----------------------------------------------------------------------------------------- reading


def check_parquet_footer(path) -> None:
    """Raise :class:`UserError` naming ``path`` when it is not a readable parquet file (e.g. a
    truncated copy: the footer, which parquet keeps at the very end, is missing)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(4)
            f.seek(max(size - 4, 0))
            tail = f.read(4)
    except OSError as exc:
        raise UserError(f"{path}: unreadable file ({first_line(exc)})") from None
    if size < 12 or head != b"PAR1" or tail != b"PAR1":
        what = "empty" if size == 0 else ("truncated or corrupt" if head == b"PAR1" else "not a parquet file")
        raise UserError(f"{path}: {what} parquet file ({size} bytes, no parquet footer)")
    try:
        pq.read_metadata(str(path))
    except Exception as exc:  # noqa: BLE001 - ArrowInvalid, OSError, ...
        raise UserError(f"{path}: corrupt parquet file (unreadable footer: {first_line(exc)})") from None


def is_our_parquet(path) -> bool:
    try:
        md = pq.read_metadata(str(path)).metadata or {}
    except Exception:  # noqa: BLE001 - not a parquet file at all
        return False
    return md.get(KEY_FORMAT, b"").decode(errors="replace").startswith("imaginenav-trajectories-parquet/")


def parquet_files(path) -> list[Path]:
    """The trajectory parquet files of ``path`` (a file, or a folder of ``*.parquet`` files)."""
    path = Path(path)
    if path.is_file():
        return [path]
    files = sorted(p for p in path.glob("*.parquet") if p.is_file())
    return [p for p in files if is_our_parquet(p)]


@dataclass(frozen=True)
class ParquetRef:
    """Where one episode lives: file and row group."""

    file: str
    row_group: int


def list_file_episodes(file) -> list[dict]:
    """The footer's episode list of one file (no image data is read). Checks it against the row groups."""
    file = Path(file)
    check_parquet_footer(file)
    try:
        pf = pq.ParquetFile(str(file))
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"{file}: unreadable parquet file ({first_line(exc)})") from None
    md = pf.metadata.metadata or {}
    if KEY_EPISODES not in md:
        raise UserError(f"{file}: not an imaginenav trajectory parquet (no '{KEY_EPISODES.decode()}' metadata)")
    missing = [c for c in REQUIRED_COLUMNS if c not in pf.schema_arrow.names]
    if missing:
        raise TrajectoryError(f"{file}: missing column(s) {', '.join(missing)}")
    try:
        episodes = json.loads(md[KEY_EPISODES])
    except json.JSONDecodeError as exc:
        raise TrajectoryError(f"{file}: corrupt episode metadata ({exc})") from None
    if len(episodes) != pf.num_row_groups:
        raise TrajectoryError(
            f"{file}: metadata lists {len(episodes)} episodes but the file has {pf.num_row_groups} row groups"
        )
    for rg, ep in enumerate(episodes):
        for key in ("episode_id", "scene_id", "num_frames"):
            if key not in ep:
                raise TrajectoryError(f"{file}: episode metadata #{rg} lacks {key!r}")
        ep["row_group"] = rg
        ep["rows"] = pf.metadata.row_group(rg).num_rows
    return episodes


def read_file_meta(file) -> dict:
    md = pq.read_metadata(str(file)).metadata or {}
    try:
        return json.loads(md.get(KEY_META, b"{}"))
    except json.JSONDecodeError:
        return {}


def read_row_group(file, row_group: int, ep_meta: dict, *, rgb: str = "decode", depth_frames: int | None = None):
    """Read one episode's row group.

    ``rgb``: ``"decode"`` (uint8 arrays), ``"bytes"`` (the stored PNG bytes, undecoded) or
    ``"none"``. ``depth_frames``: decode only the first N depth maps (the rest are None-filled
    with zeros), for callers that do not need the tail. Returns a dict with episode fields,
    ``pose`` (T, 3) float64, ``action`` (T,), ``depth`` (T, H, W) float32, and ``rgb`` (arrays or
    bytes or None). Raises :class:`TrajectoryError` naming file, episode and frame.
    """
    file = str(file)
    eid = ep_meta.get("episode_id")
    where = f"{file}: episode {eid!r}"
    n_meta = int(ep_meta["num_frames"])
    pf = pq.ParquetFile(file)
    cols = ["episode_id", "frame_index", "height", "width", "x", "y", "yaw", "action", "depth"]
    if rgb != "none":
        cols.append("rgb")
    try:
        table = pf.read_row_group(int(row_group), columns=cols)
    except Exception as exc:  # noqa: BLE001
        raise TrajectoryError(
            f"{where}: unreadable row group {row_group}, the file is corrupt ({first_line(exc)})"
        ) from None
    n = table.num_rows
    if n == 0:
        raise TrajectoryError(f"{where}: empty episode (0 frames)")
    if n != n_meta:
        raise TrajectoryError(f"{where}: mismatched lengths: metadata says {n_meta} frames, row group has {n}")
    ids = table.column("episode_id").to_pylist()
    if any(i != eid for i in ids):
        t = next(k for k, i in enumerate(ids) if i != eid)
        raise TrajectoryError(f"{where}, frame {t}: row belongs to episode {ids[t]!r}")
    fidx = table.column("frame_index").to_numpy(zero_copy_only=False)
    bad = np.nonzero(fidx != np.arange(n))[0]
    if bad.size:
        t = int(bad[0])
        raise TrajectoryError(
            f"{where}, frame {t}: non-monotonic frame indices (found frame_index {int(fidx[t])}, expected {t})"
        )
    pose = np.stack(
        [table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in ("x", "y", "yaw")], axis=1
    )
    badp = ~np.isfinite(pose).all(axis=1)
    if badp.any():
        raise TrajectoryError(f"{where}, frame {int(np.argmax(badp))}: pose is NaN or infinite")
    hs = table.column("height").to_numpy(zero_copy_only=False)
    ws = table.column("width").to_numpy(zero_copy_only=False)
    if (hs != hs[0]).any() or (ws != ws[0]).any():
        t = int(np.argmax((hs != hs[0]) | (ws != ws[0])))
        raise TrajectoryError(f"{where}, frame {t}: image size changes within the episode")
    h, w = int(hs[0]), int(ws[0])
    nd = n if depth_frames is None else max(0, min(n, int(depth_frames)))
    depth = np.zeros((n, h, w), np.float32)
    dcol = table.column("depth").slice(0, nd).to_pylist()
    for t in range(nd):
        try:
            depth[t] = encoding.decode_depth(dcol[t], h, w)
        except encoding.DecodeError as exc:
            raise TrajectoryError(f"{where}, frame {t}: {exc}") from None
    out: dict[str, Any] = dict(ep_meta)
    out.update(
        pose=pose,
        action=table.column("action").to_numpy(zero_copy_only=False).astype(np.int64),
        depth=depth,
        height=h,
        width=w,
        rgb=None,
    )
    if rgb == "bytes":
        out["rgb"] = table.column("rgb").to_pylist()
    elif rgb == "decode":
        frames = np.empty((n, h, w, 3), np.uint8)
        col = table.column("rgb").to_pylist()
        for t in range(n):
            frames[t] = decode_frame(col[t], where, t, (h, w))
        out["rgb"] = frames
    return out


def decode_frame(data: bytes, where: str, t: int, hw: tuple[int, int] | None = None) -> np.ndarray:
    """Decode one stored PNG frame, raising :class:`TrajectoryError` naming where it came from."""
    try:
        img = encoding.decode_png_rgb(data)
    except encoding.DecodeError as exc:
        raise TrajectoryError(f"{where}, frame {t}: {exc}") from None
    if hw is not None and img.shape[:2] != tuple(hw):
        raise TrajectoryError(f"{where}, frame {t}: image is {img.shape[1]}x{img.shape[0]}, row says {hw[1]}x{hw[0]}")
    return img


def check_frame(data: bytes, where: str, t: int, hw: tuple[int, int]) -> None:
    """Validate one stored PNG frame (full decode) without keeping the pixels."""
    try:
        got = encoding.check_png(data)
    except encoding.DecodeError as exc:
        raise TrajectoryError(f"{where}, frame {t}: {exc}") from None
    if got != tuple(hw):
        raise TrajectoryError(f"{where}, frame {t}: image is {got[1]}x{got[0]}, row says {hw[1]}x{hw[0]}")


def read_episode(file, row_group: int, ep_meta: dict) -> Episode:
    d = read_row_group(file, row_group, ep_meta, rgb="decode")
    ep = Episode(
        episode_id=str(d["episode_id"]),
        scene_id=str(d["scene_id"]),
        rgb=d["rgb"],
        depth=d["depth"],
        pose=d["pose"],
        action=d["action"],
        goal=dict(d.get("goal") or {}),
        success=bool(d.get("success", False)),
        info=dict(d.get("info") or {}),
    )
    return ep.validate(source=str(file))
