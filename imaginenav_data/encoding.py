"""Frame encodings on disk: PNG RGB bytes, lossless float32 depth bytes, depth image files.

RGB    PNG (8-bit, 3 channels, RGB order inside the file as PNG requires), written by OpenCV with
       a fixed compression level, so the same pixels always give the same bytes.
Depth  ``float32-le``: the raw little-endian float32 metres, row-major ``(H, W)``; lossless and
       bit-exact. Parquet compresses the column (ZSTD).
Depth files (Habitat-Web frames rendered elsewhere): ``.npy`` float32/float64 metres, or a
       16-bit PNG in millimetres.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

DEPTH_ENCODING = "float32-le"
PNG_LEVEL = 1  # fast, and PNG bytes barely shrink beyond it on rendered frames

cv2.setNumThreads(1)  # one worker = one core; -j gives the parallelism


class DecodeError(ValueError):
    """An image or depth blob that cannot be decoded (the caller adds file/episode/frame)."""


def encode_png_rgb(rgb: np.ndarray, level: int = PNG_LEVEL) -> bytes:
    """uint8 ``(H, W, 3)`` RGB → PNG bytes."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise DecodeError(f"expected uint8 (H, W, 3) RGB, got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".png", rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:  # pragma: no cover - OpenCV only fails on impossible shapes
        raise DecodeError("PNG encoding failed")
    return buf.tobytes()


def decode_png_rgb(data: bytes) -> np.ndarray:
    """PNG (or JPEG) bytes → uint8 ``(H, W, 3)`` RGB. Grey images are expanded, alpha dropped."""
    if not data:
        raise DecodeError("empty image bytes")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DecodeError("unreadable image (not a valid PNG/JPEG)")
    return _to_rgb8(img)


def check_png(data: bytes) -> tuple[int, int]:
    """Decode (to validate) without converting; returns (height, width). Raises :class:`DecodeError`."""
    if not data:
        raise DecodeError("empty image bytes")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DecodeError("unreadable image (not a valid PNG/JPEG)")
    if img.dtype != np.uint8 or (img.ndim == 3 and img.shape[2] not in (1, 3, 4)):
        raise DecodeError(f"RGB image must be 8-bit with 1, 3 or 4 channels, got {img.dtype} {img.shape}")
    return int(img.shape[0]), int(img.shape[1])


def _to_rgb8(img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        raise DecodeError(f"RGB image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.shape[2] == 4:
        img = img[:, :, :3]
    if img.shape[2] != 3:
        raise DecodeError(f"RGB image has {img.shape[2]} channels")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_rgb_file(path) -> np.ndarray:
    """An RGB image file (PNG/JPEG) → uint8 ``(H, W, 3)``."""
    data = Path(path).read_bytes()
    return decode_png_rgb(data)


def encode_depth(depth: np.ndarray) -> bytes:
    """float32 metres ``(H, W)`` → raw little-endian bytes (lossless)."""
    return np.ascontiguousarray(depth, dtype="<f4").tobytes()


def decode_depth(data: bytes, height: int, width: int) -> np.ndarray:
    """Raw little-endian float32 bytes → float32 ``(H, W)`` metres (a read-only view of ``data``)."""
    n = int(height) * int(width)
    if data is None or len(data) != 4 * n:
        got = 0 if data is None else len(data)
        raise DecodeError(f"depth blob has {got} bytes, expected {4 * n} for {height}x{width} float32")
    return np.frombuffer(data, dtype="<f4").reshape(int(height), int(width))


def read_depth_file(path, png_unit: str = "mm") -> np.ndarray:
    """A depth file → float32 ``(H, W)`` metres.

    ``.npy``: float metres (``(H, W)`` or ``(H, W, 1)``); ``.png``: 16-bit, ``png_unit`` (``mm``
    default, or ``m`` for small synthetic files).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - any parse failure is "unreadable"
            raise DecodeError(f"unreadable depth .npy ({exc})") from None
        if not np.issubdtype(arr.dtype, np.floating):
            raise DecodeError(f"depth .npy must hold float metres, got {arr.dtype}")
        arr = np.asarray(arr, dtype=np.float32)
    elif suffix == ".png":
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise DecodeError("unreadable depth PNG")
        if arr.dtype != np.uint16:
            raise DecodeError(f"depth PNG must be 16-bit (millimetres), got {arr.dtype}")
        arr = arr.astype(np.float32) * (0.001 if png_unit == "mm" else 1.0)
    else:
        raise DecodeError(f"unknown depth file type {suffix!r} (use .npy or 16-bit .png)")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise DecodeError(f"depth must be (H, W), got shape {arr.shape}")
    return np.ascontiguousarray(arr)


RESIZE_MODES = ("stretch", "crop", "pad")


def resize_region(src_w: int, src_h: int, out_w: int, out_h: int, mode: str = "stretch") -> tuple[float, float]:
    """(width, height) in source pixels of the region that fills a ``out_w`` x ``out_h`` image.

    ``stretch``: the whole source (pixels stop being square when the aspect changes); ``crop``:
    the centred part of the source with the output's aspect; ``pad``: the source plus black
    borders (a region larger than the source). The camera model of a stored image is that of
    this region: its HFOV is ``2 atan(tan(hfov / 2) * width / src_w)``.
    """
    if mode == "stretch":
        return float(src_w), float(src_h)
    a_out, a_src = out_w / out_h, src_w / src_h
    if mode == "crop":
        return (src_h * a_out, float(src_h)) if a_src > a_out else (float(src_w), src_w / a_out)
    if mode == "pad":
        return (float(src_w), src_w / a_out) if a_src > a_out else (src_h * a_out, float(src_h))
    raise ValueError(f"unknown resize mode {mode!r} (choose {', '.join(RESIZE_MODES)})")


def resize_rgb(rgb: np.ndarray, size: tuple[int, int] | None, mode: str = "stretch") -> np.ndarray:
    """Resize to ``size = (width, height)`` with INTER_AREA (no-op if ``None`` or same size).

    ``mode`` (when the aspect ratio changes): ``stretch`` the whole frame, ``crop`` its centre to
    the new aspect first, or ``pad`` it with black borders (see :func:`resize_region`).
    """
    if size is None:
        return rgb
    w, h = int(size[0]), int(size[1])
    sh, sw = rgb.shape[:2]
    if sw == w and sh == h:
        return rgb
    if mode == "stretch" or sw * h == sh * w:
        return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    rw, rh = resize_region(sw, sh, w, h, mode)
    if mode == "crop":
        cw, ch = int(round(rw)), int(round(rh))
        x0, y0 = (sw - cw) // 2, (sh - ch) // 2
        return cv2.resize(np.ascontiguousarray(rgb[y0:y0 + ch, x0:x0 + cw]), (w, h), interpolation=cv2.INTER_AREA)
    # pad: scale the whole frame into the output, centred on black
    if sw * h > sh * w:
        nw, nh = w, max(1, int(round(w * sh / sw)))
    else:
        nw, nh = max(1, int(round(h * sw / sh))), h
    inner = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA)
    out = np.zeros((h, w) + rgb.shape[2:], rgb.dtype)
    y0, x0 = (h - nh) // 2, (w - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = inner
    return out


def pre_encode(episode, level: int = PNG_LEVEL):
    """Encode an episode's frames now (e.g. in a worker process); the parquet writer reuses them."""
    episode.encoded = {
        "png_level": level,
        "rgb": [encode_png_rgb(episode.rgb[t], level) for t in range(episode.num_frames)],
        "depth": [encode_depth(episode.depth[t]) for t in range(episode.num_frames)],
    }
    return episode
