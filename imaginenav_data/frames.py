"""Labelled frames on disk: RGB + depth + per-pixel class and instance maps, for training a segmenter.

A frames dataset is a folder ``<OUT>/`` with ``frames.parquet`` (one row per frame, written in
recording order in row groups of ``ROW_GROUP_ROWS`` rows with fixed writer settings and no
timestamps: the same command and seed give the same bytes), ``card.json`` (how it was made) and
``examples.png`` (a few frames with their label maps)::

    column         type     meaning
    frame_index    int64    0, 1, ... in recording order
    scene_id       string   the house (splits by house: a scene is in train or val, never both)
    source         string   "random" (random navigable pose, heading, pitch), "demo" (a pose on a
                            human-like demonstration path) or "warp" (a warp-NVS imagined view)
    x, y, yaw      float64  camera pose in the floor frame (warp: the imagined pose)
    pitch          float32  camera pitch, radians (+ looks up)
    height, width  int32    image size
    rgb            binary   PNG, 8-bit RGB (warp holes are magenta, as the planner sees them)
    depth          binary   float32 little-endian metres, row-major (H, W), z-depth clipped to the
                            sensor range (warp holes: 0)
    semantic       binary   PNG, 8-bit grey: the class index of each pixel (``classes`` of the
                            footer), ``IGNORE_INDEX`` (255) where no label exists (warp holes)
    instance       binary   PNG, 16-bit grey: the simulator's instance id (0 = structure),
                            ``INSTANCE_HOLE`` (65535) at warp holes
    hole_fraction  float32  share of ``IGNORE_INDEX`` pixels (0 for rendered views)

Footer key-value metadata: ``imaginenav.format`` = ``FRAMES_FORMAT``, ``imaginenav.classes`` = the
JSON list of class names (index = label value) and ``imaginenav.meta`` = the JSON recording options.

This module knows the format only; the simulator side (``imaginenav_eval.demonstrators.frames``)
records the frames, the trainer (``imaginenav_train.perception``) reads them.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from imaginenav_data import encoding
from imaginenav_data.errors import UserError, first_line

FRAMES_FORMAT = "imaginenav-frames-parquet/1"
FRAMES_FILE = "frames.parquet"
ROW_GROUP_ROWS = 256
IGNORE_INDEX = 255
INSTANCE_HOLE = 65535
SOURCES = ("random", "demo", "warp")
KEY_FORMAT = b"imaginenav.format"
KEY_CLASSES = b"imaginenav.classes"
KEY_META = b"imaginenav.meta"

FRAME_SCHEMA = pa.schema(
    [
        ("frame_index", pa.int64()),
        ("scene_id", pa.string()),
        ("source", pa.string()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("yaw", pa.float64()),
        ("pitch", pa.float32()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("rgb", pa.binary()),
        ("depth", pa.binary()),
        ("semantic", pa.binary()),
        ("instance", pa.binary()),
        ("hole_fraction", pa.float32()),
    ]
)
LABEL_COLUMNS = ("semantic",)
WRITER_OPTIONS = dict(
    compression={name: ("NONE" if name == "rgb" else "ZSTD") for name in FRAME_SCHEMA.names},
    use_dictionary=["scene_id", "source"],
    write_statistics=["frame_index", "height", "width"],
    version="2.6",
)


# ------------------------------------------------------------------------------ encodings


def encode_label_png(label: np.ndarray) -> bytes:
    """uint8 ``(H, W)`` class map → 8-bit grey PNG bytes (fixed compression: same pixels, same bytes)."""
    a = np.asarray(label)
    if a.dtype != np.uint8 or a.ndim != 2:
        raise ValueError(f"expected a uint8 (H, W) label map, got {a.dtype} {a.shape}")
    ok, buf = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, encoding.PNG_LEVEL])
    if not ok:  # pragma: no cover
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def encode_instance_png(instance: np.ndarray) -> bytes:
    """uint16 ``(H, W)`` instance map → 16-bit grey PNG bytes."""
    a = np.asarray(instance)
    if a.dtype != np.uint16 or a.ndim != 2:
        raise ValueError(f"expected a uint16 (H, W) instance map, got {a.dtype} {a.shape}")
    ok, buf = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, encoding.PNG_LEVEL])
    if not ok:  # pragma: no cover
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def decode_grey_png(data: bytes, dtype) -> np.ndarray:
    """An 8- or 16-bit grey PNG → ``(H, W)`` array of ``dtype`` (uint8 / uint16)."""
    if not data:
        raise encoding.DecodeError("empty label bytes")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.dtype(dtype):
        got = "unreadable" if img is None else f"{img.dtype} {img.shape}"
        raise encoding.DecodeError(f"label map must be a grey {np.dtype(dtype)} PNG, got {got}")
    return img


# ------------------------------------------------------------------------------ pictures


# tab20's colours (distinct hues, light and dark of each), then greys; index = class
_PALETTE = ((0, 0, 0), (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213),
            (196, 156, 148), (227, 119, 194), (188, 189, 34), (127, 127, 127), (219, 219, 141), (23, 190, 207),
            (158, 218, 229), (247, 182, 210))


def class_colours(n: int) -> np.ndarray:
    """A fixed (n + 1, 3) uint8 palette: one colour per class (0, background, black), the last (ignore) black."""
    pal = np.array([_PALETTE[i % len(_PALETTE)] for i in range(n)] + [(0, 0, 0)], np.uint8)
    return pal


def colour_labels(label: np.ndarray, n_classes: int) -> np.ndarray:
    """uint8 (H, W, 3) picture of a label map (``IGNORE_INDEX``: black)."""
    pal = class_colours(n_classes)
    lab = np.asarray(label).astype(np.int64)
    return pal[np.where(lab == IGNORE_INDEX, n_classes, np.minimum(lab, n_classes))]



# ------------------------------------------------------------------------------ writing


class FrameWriter:
    """Buffer encoded frame rows and write fixed-size row groups to ``<folder>/frames.parquet``."""

    def __init__(self, folder, classes, meta: dict):
        self.path = Path(folder) / FRAMES_FILE
        self.classes = list(classes)
        if len(self.classes) >= IGNORE_INDEX:
            raise ValueError(f"at most {IGNORE_INDEX} classes fit an 8-bit label map")
        self.meta = dict(meta)
        self._writer = pq.ParquetWriter(str(self.path), FRAME_SCHEMA, **WRITER_OPTIONS)
        self._buf: dict[str, list] = {name: [] for name in FRAME_SCHEMA.names}
        self.num_frames = 0

    def add(self, row: dict) -> None:
        """One frame: the schema's columns except ``frame_index`` (images already encoded)."""
        b = self._buf
        b["frame_index"].append(self.num_frames)
        for name in FRAME_SCHEMA.names[1:]:
            b[name].append(row[name])
        self.num_frames += 1
        if len(b["frame_index"]) >= ROW_GROUP_ROWS:
            self._flush()

    def _flush(self) -> None:
        b = self._buf
        if not b["frame_index"]:
            return
        table = pa.table({n: pa.array(b[n], FRAME_SCHEMA.field(n).type) for n in FRAME_SCHEMA.names},
                         schema=FRAME_SCHEMA)
        self._writer.write_table(table, row_group_size=len(b["frame_index"]))
        for n in FRAME_SCHEMA.names:
            b[n].clear()

    def close(self) -> None:
        if self._writer is None:
            return
        self._flush()
        self._writer.add_key_value_metadata({
            KEY_FORMAT.decode(): FRAMES_FORMAT,
            KEY_CLASSES.decode(): json.dumps(self.classes),
            KEY_META.decode(): json.dumps(self.meta, sort_keys=True),
        })
        self._writer.close()
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            finally:
                self._writer = None


def encode_frame(*, scene_id: str, source: str, pose, pitch: float, rgb, depth, label, instance) -> dict:
    """A row for :meth:`FrameWriter.add` from arrays: rgb uint8 (H, W, 3), depth float32 (H, W), label
    uint8 (H, W) (``IGNORE_INDEX`` = no label), instance (H, W) ints (negative = hole)."""
    label = np.asarray(label, np.uint8)
    inst = np.asarray(instance)
    inst = np.where(inst < 0, INSTANCE_HOLE, np.minimum(inst, INSTANCE_HOLE - 1)).astype(np.uint16)
    h, w = label.shape
    return {
        "scene_id": str(scene_id), "source": str(source),
        "x": float(pose[0]), "y": float(pose[1]), "yaw": float(pose[2]), "pitch": float(pitch),
        "height": int(h), "width": int(w),
        "rgb": encoding.encode_png_rgb(np.ascontiguousarray(rgb)),
        "depth": encoding.encode_depth(depth),
        "semantic": encode_label_png(label),
        "instance": encode_instance_png(inst),
        "hole_fraction": float(np.mean(label == IGNORE_INDEX)),
    }


# ------------------------------------------------------------------------------ reading


def frames_file(path) -> Path:
    """The ``frames.parquet`` of a dataset folder (or the file itself); a one-line error if absent."""
    p = Path(path)
    f = p / FRAMES_FILE if p.is_dir() else p
    if not f.is_file():
        if p.is_dir():
            raise UserError(f"{p}: not a frames dataset (no {FRAMES_FILE}; record one with imaginenav collect-frames)")
        raise UserError(f"{p}: no such frames dataset")
    return f


def read_frames_meta(path) -> dict:
    """``{"file", "classes", "meta", "num_frames", "scenes"}`` of a frames dataset, checked.

    A file that is not ours, lacks the label maps or has no class list is a one-line
    :class:`UserError` naming it."""
    f = frames_file(path)
    try:
        pf = pq.ParquetFile(str(f))
    except Exception as exc:  # noqa: BLE001 - any parquet failure is "unreadable"
        raise UserError(f"{f}: unreadable parquet file ({first_line(exc)})") from None
    kv = pf.metadata.metadata or {}
    if kv.get(KEY_FORMAT) != FRAMES_FORMAT.encode():
        got = kv.get(KEY_FORMAT, b"").decode(errors="replace") or "none"
        raise UserError(f"{f}: not a labelled frames dataset (format {got!r}, expected {FRAMES_FORMAT!r})")
    names = set(pf.schema_arrow.names)
    missing = [c for c in FRAME_SCHEMA.names if c not in names]
    if missing:
        raise UserError(f"{f}: frames dataset without column(s) {', '.join(missing)} (label maps are needed)")
    try:
        classes = json.loads(kv[KEY_CLASSES].decode())
        meta = json.loads(kv.get(KEY_META, b"{}").decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise UserError(f"{f}: frames dataset without a readable class list (footer key imaginenav.classes)") from None
    if not (isinstance(classes, list) and classes and all(isinstance(c, str) for c in classes)):
        raise UserError(f"{f}: the class list must be a non-empty list of names")
    return {"file": f, "classes": classes, "meta": meta, "num_frames": int(pf.metadata.num_rows)}


def read_frame_table(path, columns=None) -> pa.Table:
    """The rows of a frames dataset (every column, or ``columns``)."""
    f = frames_file(path)
    return pq.read_table(str(f), columns=columns)


def decode_row(table: pa.Table, i: int) -> dict:
    """Row ``i`` of a frames table decoded: rgb uint8 (H, W, 3), depth float32 (H, W), semantic uint8 (H, W),
    instance uint16 (H, W), plus the scalar columns."""
    r = {n: table.column(n)[i].as_py() for n in table.column_names}
    h, w = int(r["height"]), int(r["width"])
    if "rgb" in r:
        r["rgb"] = encoding.decode_png_rgb(r["rgb"])
    if "depth" in r:
        r["depth"] = encoding.decode_depth(r["depth"], h, w)
    if "semantic" in r:
        r["semantic"] = decode_grey_png(r["semantic"], np.uint8)
    if "instance" in r:
        r["instance"] = decode_grey_png(r["instance"], np.uint16)
    return r
