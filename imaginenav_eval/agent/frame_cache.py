"""Results of per-frame perception kept for frames the agent has seen before (exact reuse).

In the noise-free simulator a pose gives a byte-identical frame, and an agent that has not found its
goal yet loops: on 10 grid-val InsINav episodes (Where2Imagine, oracle views, geometric controller,
4,646 steps) 2,134 of the frames the SIFT detector was asked about (46 %) had been seen before, all of
them within the previous 64 distinct frames (16 frames caught 7). So the detectors keep the result of
a deterministic function of one frame (SIFT features, the segmenter's labels) for the last
:data:`FRAME_CACHE_SIZE` distinct frames and reuse it when the same bytes come again. The result is
the one the computation gives (same keypoints, same labels), so every metric is unchanged; only the
time differs. Under RGB or depth noise frames never repeat and the cache costs one hash per frame
(~0.02 ms at 128x128).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

FRAME_CACHE_SIZE = 128
FRAME_CACHE_BYTES = 64 << 20  # noisy frames never repeat, and SIFT finds ~7x the keypoints in them: bound the memory
_MISSING = object()


def nbytes(value) -> int:
    """The bytes of the numpy arrays in ``value`` (an array, or tuples / lists / dicts of them)."""
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(nbytes(v) for v in value)
    if isinstance(value, dict):
        return sum(nbytes(v) for v in value.values())
    return 0


def frame_key(*arrays, extra: tuple = ()) -> bytes:
    """A digest of ``arrays``' shapes, dtypes and bytes (None: absent) and of ``extra``."""
    h = hashlib.blake2b(digest_size=20)
    h.update(repr(extra).encode())
    for a in arrays:
        if a is None:
            h.update(b"\x00none")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.digest()


class FrameCache:
    """A least-recently-used map from :func:`frame_key` digests to results: at most ``size`` entries (0: off)
    whose arrays hold at most ``max_bytes`` together (the least recently used go first)."""

    def __init__(self, size: int = FRAME_CACHE_SIZE, max_bytes: int = FRAME_CACHE_BYTES):
        if int(size) != size or size < 0:
            raise ValueError(f"frame cache size must be a whole number >= 0, got {size}")
        if int(max_bytes) != max_bytes or max_bytes < 0:
            raise ValueError(f"frame cache max_bytes must be a whole number >= 0, got {max_bytes}")
        self.size = int(size)
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self._d: OrderedDict = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: bytes, compute):
        """The result kept for ``key``, else ``compute()`` (kept for next time)."""
        if self.size:
            hit = self._d.get(key, _MISSING)
            if hit is not _MISSING:
                self._d.move_to_end(key)
                self.hits += 1
                return hit[0]
        self.misses += 1
        v = compute()
        n = nbytes(v)
        if self.size and n <= self.max_bytes:
            self._d[key] = (v, n)
            self.bytes += n
            while len(self._d) > self.size or self.bytes > self.max_bytes:
                self.bytes -= self._d.popitem(last=False)[1][1]
        return v

    def clear(self) -> None:
        self._d.clear()
        self.bytes = 0

    def __len__(self) -> int:
        return len(self._d)
