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
_MISSING = object()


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
    """A least-recently-used map from :func:`frame_key` digests to results (``size`` entries; 0: off)."""

    def __init__(self, size: int = FRAME_CACHE_SIZE):
        if int(size) != size or size < 0:
            raise ValueError(f"frame cache size must be a whole number >= 0, got {size}")
        self.size = int(size)
        self._d: OrderedDict = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: bytes, compute):
        """The result kept for ``key``, else ``compute()`` (kept for next time)."""
        if self.size:
            v = self._d.get(key, _MISSING)
            if v is not _MISSING:
                self._d.move_to_end(key)
                self.hits += 1
                return v
        self.misses += 1
        v = compute()
        if self.size:
            self._d[key] = v
            if len(self._d) > self.size:
                self._d.popitem(last=False)
        return v

    def clear(self) -> None:
        self._d.clear()

    def __len__(self) -> int:
        return len(self._d)
