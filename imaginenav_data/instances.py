"""Object-instance crops on disk: the training data of the InsINav instance matcher (issue #19).

An instance-crops dataset is a folder ``<OUT>/`` with ``crops.parquet`` (one row per crop, written in
recording order in row groups of ``ROW_GROUP_ROWS`` rows with fixed writer settings and no
timestamps: the same command and seed give the same bytes), ``card.json`` (how it was made) and
``examples.png`` (a goal crop and views of a few instances)::

    column        type     meaning
    crop_index    int64    0, 1, ... in recording order
    scene_id      string   the house (splits by house: a scene is in train or val, never both)
    object_id     int32    the simulator's instance id in that house (scene_id + object_id = one instance)
    category      string   the instance's ObjectNav category (``classes`` of the footer)
    look          string   what the instance looks like (its material variant and model size): two
                           instances of one house with the same look are identical twins (the chairs
                           around one table share theirs), which no appearance can tell apart
    source        string   "goal" (cut from the instance's goal image, rendered the way ``sim episodes``
                           renders InsINav goal images) or "view" (cut from another view of the house)
    frame         int32    the rendered frame in its house the crop was cut from (crops of one frame
                           share it)
    pixels        int32    the instance's visible pixels in that frame (at the frame's size)
    distance      float32  metres from the camera to the instance's centre
    pitch         float32  camera pitch, radians (+ looks up)
    rgb           binary   PNG, 8-bit RGB, ``size`` x ``size``: the square box around the instance's
                           mask, grown by ``margin`` on each side, zero-padded outside the frame
    mask          binary   PNG, 8-bit grey, same box: 255 on the instance's pixels, else 0

Footer key-value metadata: ``imaginenav.format`` = ``CROPS_FORMAT``, ``imaginenav.classes`` = the JSON
list of categories, ``imaginenav.meta`` = the JSON recording options.

:func:`crop_instance` is THE crop: the recorder cuts training crops with it from ground-truth
instance masks, and the agent's matcher cuts crops with it from the segmenter's predicted masks.
This module knows the format only; the simulator side (``imaginenav_eval.demonstrators.instances``)
records the crops, the trainer (``imaginenav_train.matcher``) reads them.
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

CROPS_FORMAT = "imaginenav-instance-crops-parquet/1"
CROPS_FILE = "crops.parquet"
ROW_GROUP_ROWS = 1024
CROP_SIZE = 64
CROP_MARGIN = 0.15
SOURCES = ("goal", "view")
KEY_FORMAT = b"imaginenav.format"
KEY_CLASSES = b"imaginenav.classes"
KEY_META = b"imaginenav.meta"

CROP_SCHEMA = pa.schema(
    [
        ("crop_index", pa.int64()),
        ("scene_id", pa.string()),
        ("object_id", pa.int32()),
        ("category", pa.string()),
        ("look", pa.string()),
        ("source", pa.string()),
        ("frame", pa.int32()),
        ("pixels", pa.int32()),
        ("distance", pa.float32()),
        ("pitch", pa.float32()),
        ("rgb", pa.binary()),
        ("mask", pa.binary()),
    ]
)
WRITER_OPTIONS = dict(
    compression={name: ("NONE" if name == "rgb" else "ZSTD") for name in CROP_SCHEMA.names},
    use_dictionary=["scene_id", "category", "source"],
    write_statistics=["crop_index", "object_id"],
    version="2.6",
)


# ------------------------------------------------------------------------------ the crop


def crop_box(mask: np.ndarray, margin: float = CROP_MARGIN) -> tuple[int, int, int] | None:
    """(centre row, centre col, side) of the square box around ``mask``'s pixels, grown by ``margin`` of its
    larger side on each side (at least 8 px); None for an empty mask."""
    rows = np.flatnonzero(np.asarray(mask).any(1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(np.asarray(mask).any(0))
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    side = max(8, int(round(max(r1 - r0, c1 - c0) * (1.0 + 2.0 * margin))))
    return (r0 + r1) // 2, (c0 + c1) // 2, side


def crop_instance(rgb: np.ndarray, mask: np.ndarray, size: int = CROP_SIZE,
                  margin: float = CROP_MARGIN) -> tuple[np.ndarray, np.ndarray] | None:
    """The square crop of ``rgb`` (H, W, 3) uint8 around ``mask`` (H, W) bool and the mask in it, both resized to
    ``size`` x ``size`` (area / nearest); parts of the box outside the frame are zero. None for an empty mask."""
    box = crop_box(mask, margin)
    if box is None:
        return None
    cr, cc, side = box
    h, w = mask.shape
    r0, c0 = cr - side // 2, cc - side // 2
    src_r0, src_c0 = max(r0, 0), max(c0, 0)
    src_r1, src_c1 = min(r0 + side, h), min(c0 + side, w)
    canvas = np.zeros((side, side, 3), np.uint8)
    mcanvas = np.zeros((side, side), np.uint8)
    canvas[src_r0 - r0:src_r1 - r0, src_c0 - c0:src_c1 - c0] = np.asarray(rgb)[src_r0:src_r1, src_c0:src_c1]
    mcanvas[src_r0 - r0:src_r1 - r0, src_c0 - c0:src_c1 - c0] = np.asarray(mask)[src_r0:src_r1, src_c0:src_c1]
    interp = cv2.INTER_AREA if side >= size else cv2.INTER_LINEAR
    img = cv2.resize(canvas, (size, size), interpolation=interp)
    m = cv2.resize(mcanvas, (size, size), interpolation=cv2.INTER_NEAREST)
    return img, (m > 0).astype(np.uint8) * 255


# ------------------------------------------------------------------------------ writing


def _png_grey(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a, np.uint8), [cv2.IMWRITE_PNG_COMPRESSION,
                                                                         encoding.PNG_LEVEL])
    if not ok:  # pragma: no cover
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def encode_crop(*, scene_id: str, object_id: int, category: str, look: str, source: str, frame: int, pixels: int,
                distance: float, pitch: float, rgb, mask) -> dict:
    """A row for :meth:`CropWriter.add` from a crop (rgb uint8 (S, S, 3), mask uint8 (S, S) 0/255)."""
    if source not in SOURCES:
        raise ValueError(f"source: expected one of {SOURCES}, got {source!r}")
    return {"scene_id": str(scene_id), "object_id": int(object_id), "category": str(category), "look": str(look),
            "source": source, "frame": int(frame), "pixels": int(pixels), "distance": float(distance),
            "pitch": float(pitch), "rgb": encoding.encode_png_rgb(np.ascontiguousarray(rgb)),
            "mask": _png_grey(mask)}


class CropWriter:
    """Buffer encoded crop rows and write fixed-size row groups to ``<folder>/crops.parquet``."""

    def __init__(self, folder, classes, meta: dict):
        self.path = Path(folder) / CROPS_FILE
        self.classes = list(classes)
        self.meta = dict(meta)
        self._writer = pq.ParquetWriter(str(self.path), CROP_SCHEMA, **WRITER_OPTIONS)
        self._buf: dict[str, list] = {name: [] for name in CROP_SCHEMA.names}
        self.num_crops = 0

    def add(self, row: dict) -> None:
        b = self._buf
        b["crop_index"].append(self.num_crops)
        for name in CROP_SCHEMA.names[1:]:
            b[name].append(row[name])
        self.num_crops += 1
        if len(b["crop_index"]) >= ROW_GROUP_ROWS:
            self._flush()

    def _flush(self) -> None:
        b = self._buf
        if not b["crop_index"]:
            return
        table = pa.table({n: pa.array(b[n], CROP_SCHEMA.field(n).type) for n in CROP_SCHEMA.names},
                         schema=CROP_SCHEMA)
        self._writer.write_table(table, row_group_size=len(b["crop_index"]))
        for n in CROP_SCHEMA.names:
            b[n].clear()

    def close(self) -> None:
        if self._writer is None:
            return
        self._flush()
        self._writer.add_key_value_metadata({
            KEY_FORMAT.decode(): CROPS_FORMAT,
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


# ------------------------------------------------------------------------------ reading


def crops_file(path) -> Path:
    p = Path(path)
    f = p / CROPS_FILE if p.is_dir() else p
    if not f.is_file():
        if p.is_dir():
            raise UserError(f"{p}: not an instance-crops dataset (no {CROPS_FILE}; record one with imaginenav "
                            "collect-instances)")
        raise UserError(f"{p}: no such instance-crops dataset")
    return f


def read_crops_meta(path) -> dict:
    """``{"file", "classes", "meta", "num_crops"}`` of an instance-crops dataset, checked (a file that is not
    one is a one-line :class:`UserError` naming it)."""
    f = crops_file(path)
    try:
        pf = pq.ParquetFile(str(f))
    except Exception as exc:  # noqa: BLE001 - any parquet failure is "unreadable"
        raise UserError(f"{f}: unreadable parquet file ({first_line(exc)})") from None
    kv = pf.metadata.metadata or {}
    if kv.get(KEY_FORMAT) != CROPS_FORMAT.encode():
        got = kv.get(KEY_FORMAT, b"").decode(errors="replace") or "none"
        raise UserError(f"{f}: not an instance-crops dataset (format {got!r}, expected {CROPS_FORMAT!r})")
    names = set(pf.schema_arrow.names)
    missing = [c for c in CROP_SCHEMA.names if c not in names]
    if missing:
        raise UserError(f"{f}: instance-crops dataset without column(s) {', '.join(missing)}")
    try:
        classes = json.loads(kv[KEY_CLASSES].decode())
        meta = json.loads(kv.get(KEY_META, b"{}").decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise UserError(f"{f}: instance-crops dataset without a readable class list") from None
    return {"file": f, "classes": classes, "meta": meta, "num_crops": int(pf.metadata.num_rows)}


def load_crops(path, progress: bool = False) -> dict:
    """Every crop decoded into memory: ``rgb`` (N, S, S, 3) uint8, ``mask`` (N, S, S) uint8 0/1, and the
    scalar columns as numpy arrays / lists; plus ``classes`` and ``meta``."""
    from tqdm import tqdm

    meta = read_crops_meta(path)
    f = meta["file"]
    t = pq.read_table(str(f))
    n = t.num_rows
    if n == 0:
        raise UserError(f"{f}: the dataset holds no crops")
    rgb_c, mask_c = t.column("rgb"), t.column("mask")
    first = encoding.decode_png_rgb(rgb_c[0].as_py())
    s = first.shape[0]
    rgb = np.empty((n, s, s, 3), np.uint8)
    mask = np.empty((n, s, s), np.uint8)
    for i in tqdm(range(n), desc="load crops", unit="crop", disable=not progress):
        try:
            im = encoding.decode_png_rgb(rgb_c[i].as_py())
        except encoding.DecodeError as exc:
            raise UserError(f"{f}: crop {i}: {exc}") from None
        m = cv2.imdecode(np.frombuffer(mask_c[i].as_py(), np.uint8), cv2.IMREAD_UNCHANGED)
        if im.shape != (s, s, 3) or m is None or m.shape != (s, s):
            raise UserError(f"{f}: crop {i}: expected {s}x{s} image and mask")
        rgb[i] = im
        mask[i] = m > 0
    out = {"rgb": rgb, "mask": mask, "classes": meta["classes"], "meta": meta["meta"], "file": str(f)}
    for name in ("scene_id", "category", "look", "source"):
        out[name] = t.column(name).to_pylist()
    for name in ("object_id", "frame", "pixels"):
        out[name] = t.column(name).to_numpy().astype(np.int64)
    for name in ("distance", "pitch"):
        out[name] = t.column(name).to_numpy().astype(np.float32)
    return out
