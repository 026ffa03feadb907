"""Selective Foveation Memory (the paper's Section "Selective Foveation Memory"), and its ablation rows.

The algorithm
-------------
Every observation ``I_i`` is embedded (:mod:`imaginenav_eval.agent.encoders`) into ``f_i``.
Consecutive frames have the cosine similarity ``s_{i,i+1} = f_i·f_{i+1} / (|f_i||f_{i+1}|)``;
with a threshold ``tau``, frames ``i`` and ``i+1`` share a *segment* when ``s_{i,i+1} > tau`` and
``I_{i+1}`` opens a new one otherwise. A segment's *keyframe* is its frame nearest its mean
embedding, ``k = argmin_j ||f_j - mu||`` (the paper's Eq. on keyframe selection; ties: the earliest
frame).

Kinds (``make_memory(kind, encoder, **opts)``; the rows of the paper's memory table):

* ``global``: walking backwards from now, the *recent* tier segments with ``tau_r`` (0.8) until it
  holds ``n_recent`` keyframes, the *medium* tier continues with ``tau_m`` (0.73) until ``n_medium``,
  and the *distant* tier segments everything older with ``tau_d`` (0.6). Recomputed over the whole
  history at every update: O(history) time and memory per step, as the paper says.
* ``incremental``: the paper's streaming variant. Each new frame is compared with the last frame of
  the active segment (absorbed when the similarity exceeds ``tau_r``); a closed segment becomes a
  keyframe in a short-term buffer together with its boundary similarity (the similarity that
  closed the segment before it); a full buffer hands its oldest keyframe to the medium tier, which
  groups adjacent keyframes with the *recorded* similarities (never recomputed) by ``tau_m`` into
  "keyframes of keyframes"; a full medium tier hands its oldest on to the distant tier, which groups
  them the same way by ``tau_d``. A group's representative is the member keyframe nearest the mean
  embedding of all the frames the group covers (each keyframe carries its segment's embedding sum
  and frame count, so that mean costs nothing to recompute). Because every ``tau_m``/``tau_d``
  boundary is also a ``tau_r`` boundary and the recorded similarities are exactly the consecutive
  ones there, the tiers partition the frames exactly as ``global`` does; only the representative
  may differ (the paper's "minor quantization error"). Bounded: the active segment is closed after
  ``max_segment`` frames, an open group after ``max_group`` keyframes (such a forced boundary
  records its true similarity, which is above the thresholds, so the next tier groups across it
  again), and when the distant tier exceeds ``max_distant`` keyframes its two adjacent keyframes
  with the highest recorded boundary similarity merge. Every step therefore touches O(1) state.
* ``uniform``: one threshold (``tau_r``, 0.8) over the whole history (the paper's "Uniform" row).
* ``full``: every frame is a keyframe (the paper's "Full" row). ``none``: no memory ("w/o").

API: ``mem.reset()``; ``mem.add(rgb, pose, step, embedding=None)``; ``mem.keyframes()`` → the
current memory content as :class:`~imaginenav_eval.agent.types.Keyframe` (oldest first, tier set),
for the planner; ``mem.segments()`` → ``(tier, first_step, last_step, keyframe_step)`` per keyframe;
``mem.history()`` → every keyframe that was ever part of the memory content, once per (step, tier),
with the step at which it first appeared (for drawing, the paper's Fig. 8); ``mem.stats()``.

Thresholds: the paper's (set for DINOv2) by default; ``thresholds=`` a dict or a JSON file written
by ``imaginenav memory calibrate`` (fitted for one encoder by
:mod:`imaginenav_eval.agent.memory_calibration`), or ``"auto"``: the calibration file stored next to
the encoder's weights when there is one, else the paper's values (:func:`load_thresholds`).
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.types import Keyframe, Variant, choose_variant

PAPER_THRESHOLDS = {"tau_r": 0.8, "tau_m": 0.73, "tau_d": 0.6}
# Tier sizes (not given by the paper). 8 recent keyframes at the paper's uniform density (58.3
# keyframes per 122.3 frames at tau 0.8) span ~17 frames, about one and a half planning cycles of
# T = 11 steps; 8 medium keyframes span several more cycles; with the distant tier this gives the
# paper's ~22 keyframes over its average episode (see ``imaginenav memory calibrate``).
DEFAULT_N_RECENT = 8
DEFAULT_N_MEDIUM = 8
DEFAULT_MAX_SEGMENT = 64
DEFAULT_MAX_GROUP = 64
DEFAULT_MAX_DISTANT = 32
TIERS = ("distant", "medium", "recent")


# ----------------------------------------------------------------------------------------- helpers


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine similarity of two vectors (0 when one of them is zero)."""
    na = float(np.linalg.norm(a))
    nb = float(np.linalg.norm(b))
    if na == 0.0 or nb == 0.0:
        return 0.0
    return float(np.dot(a, b)) / (na * nb)


def consecutive_similarities(emb: np.ndarray) -> np.ndarray:
    """``s[i]`` = cosine similarity of rows ``i`` and ``i + 1`` (length ``len(emb) - 1``)."""
    emb = np.asarray(emb, np.float64)
    if len(emb) < 2:
        return np.zeros(0)
    n = np.linalg.norm(emb, axis=1)
    dots = np.einsum("ij,ij->i", emb[:-1], emb[1:])
    den = n[:-1] * n[1:]
    return np.where(den > 0, dots / np.where(den > 0, den, 1.0), 0.0)


def keyframe_index(emb: np.ndarray) -> int:
    """Index of the row nearest the rows' mean (the paper's argmin ||f_j - mu||; ties: the first)."""
    emb = np.asarray(emb, np.float64)
    d = np.linalg.norm(emb - emb.mean(axis=0), axis=1)
    return int(np.argmin(d))


def segment_bounds(sims: np.ndarray, tau: float, lo: int, hi: int) -> list[tuple[int, int]]:
    """Segments of frames ``lo..hi`` (inclusive) at threshold ``tau``, oldest first.

    ``sims[i]`` is the similarity of frames ``i`` and ``i + 1``; a boundary lies before frame
    ``i + 1`` wherever ``sims[i] <= tau``.
    """
    if hi < lo:
        return []
    cut = np.flatnonzero(np.asarray(sims[lo:hi]) <= tau) + lo + 1  # first frames of new segments
    starts = [lo, *cut.tolist()]
    ends = [*(c - 1 for c in cut.tolist()), hi]
    return list(zip(starts, ends))


def last_segments(sims: np.ndarray, tau: float, hi: int, quota: int) -> list[tuple[int, int]]:
    """``segment_bounds(sims, tau, 0, hi)[-quota:]`` without listing the older segments."""
    cut = np.flatnonzero(np.asarray(sims[:hi]) <= tau) + 1  # first frames of new segments
    if len(cut) < quota:
        return segment_bounds(sims, tau, 0, hi)
    starts = cut[len(cut) - quota:].tolist()
    return list(zip(starts, [s - 1 for s in starts[1:]] + [hi]))


def load_thresholds(thresholds, encoder=None) -> dict:
    """``{"tau_r", "tau_m", "tau_d"}`` from None (the paper's), a dict, a calibration JSON file, or
    ``"auto"`` (the file next to the encoder's weights if it has one, else the paper's)."""
    if thresholds is None:
        return dict(PAPER_THRESHOLDS)
    source = None
    if isinstance(thresholds, str) and thresholds == "auto":
        path = getattr(encoder, "thresholds_path", None)
        if path is None or not Path(path).is_file():
            return dict(PAPER_THRESHOLDS)
        thresholds = Path(path)
    if isinstance(thresholds, (str, Path)):
        source = Path(thresholds)
        try:
            data = json.loads(source.read_text())
        except FileNotFoundError:
            raise UserError(f"{source}: no such thresholds file") from None
        except (OSError, ValueError) as exc:
            raise UserError(f"{source}: not a readable thresholds JSON ({exc})") from None
        if not isinstance(data, dict):
            raise UserError(f"{source}: not a thresholds JSON (expected an object with tau_r, tau_m, tau_d)")
        want = data.get("encoder_kind")
        data = data.get("thresholds", data)
        have = getattr(encoder, "kind", None)
        if want and have and want != have:
            raise UserError(f"{source}: thresholds were fitted for the {want!r} encoder, not {have!r}")
    else:
        data = thresholds
    where = str(source) if source is not None else "thresholds"
    if not isinstance(data, dict):
        raise UserError(f"{where}: expected tau_r, tau_m, tau_d")
    out = {}
    for k in ("tau_r", "tau_m", "tau_d"):
        if k not in data:
            raise UserError(f"{where}: missing {k}")
        try:
            v = float(data[k])
        except (TypeError, ValueError):
            raise UserError(f"{where}: {k} must be a number, got {data[k]!r}") from None
        if not -1.0 <= v <= 1.0:
            raise UserError(f"{where}: {k} = {v} is not a cosine similarity in [-1, 1]")
        out[k] = v
    if not out["tau_d"] <= out["tau_m"] <= out["tau_r"]:
        raise UserError(f"{where}: need tau_d <= tau_m <= tau_r, got {out['tau_d']}, {out['tau_m']}, {out['tau_r']}")
    return out


# ------------------------------------------------------------------------------------------- base


class Memory:
    """Common bookkeeping: embedding, timing, history. Subclasses implement ``_add`` and ``_content``."""

    name = "memory"

    def __init__(self, encoder=None, *, keep_history: bool = True, keep_rgb: bool = True):
        self.encoder = encoder
        self.keep_history = bool(keep_history)
        self.keep_rgb = bool(keep_rgb)
        self.reset()

    # -- public API
    def reset(self) -> None:
        self._frames = 0
        self._upd = {"n": 0, "sum": 0.0, "max": 0.0, "last": 0.0}  # running update-time stats (O(1))
        self._hist: list[Keyframe] = []
        self._hist_seen: set[tuple[int, str]] = set()
        self._hist_first: list[int | None] = []
        self._last_step = None
        self._reset()

    def add(self, rgb, pose, step: int, embedding=None) -> None:
        """Take in one observation (``rgb`` (H, W, 3) uint8, odometry ``pose``, its ``step``)."""
        t0 = time.perf_counter()
        if self._last_step is not None and int(step) <= self._last_step:
            raise ValueError(f"memory: steps must increase (got {step} after {self._last_step})")
        if embedding is None and self._needs_embedding:
            if self.encoder is None:
                raise ValueError(f"memory {self.name!r}: no encoder and no embedding given")
            embedding = self.encoder.embed(np.asarray(rgb)[None])[0]
        emb = None if embedding is None else np.asarray(embedding, np.float32).reshape(-1)
        pose = np.asarray(pose, np.float64).copy()
        # a copy: a simulator may hand out the same buffer every step
        rgb = np.array(rgb, copy=True) if (self.keep_rgb and rgb is not None) else None
        self._add(rgb, pose, int(step), emb)
        self._frames += 1
        self._last_step = int(step)
        dt = time.perf_counter() - t0
        u = self._upd
        u["n"] += 1
        u["sum"] += dt
        u["max"] = max(u["max"], dt)
        u["last"] = dt

    def keyframes(self) -> list[Keyframe]:
        """The memory content now (oldest first), for the planner."""
        kfs = self._content()
        if self.keep_history:
            for k in kfs:
                key = (k.step, k.tier)
                if key not in self._hist_seen:
                    self._hist_seen.add(key)
                    self._hist.append(Keyframe(step=k.step, pose=k.pose, tier=k.tier, rgb=k.rgb,
                                               embedding=k.embedding))
                    self._hist_first.append(self._last_step)
        return kfs

    def history(self) -> list[dict]:
        """Every keyframe that was ever part of :meth:`keyframes` (once per (step, tier)):
        ``{"keyframe": Keyframe, "first_seen_step": int}`` in order of appearance. Recorded when
        :meth:`keyframes` is called (the agent calls it once per planning cycle), so a keyframe that
        lived only between two reads is not in it."""
        return [{"keyframe": k, "first_seen_step": s} for k, s in zip(self._hist, self._hist_first)]

    def segments(self) -> list[tuple[str, int, int, int]]:
        """``(tier, first_step, last_step, keyframe_step)`` of each keyframe now, oldest first."""
        return self._segments()

    def stats(self) -> dict:
        kfs = self._content()
        per_tier: dict[str, int] = {}
        for k in kfs:
            per_tier[k.tier] = per_tier.get(k.tier, 0) + 1
        u = self._upd
        return {
            "memory": self.name,
            "encoder": getattr(self.encoder, "name", None),
            "frames": self._frames,
            "count": len(kfs),
            "per_tier": per_tier,
            "update_ms_mean": (u["sum"] / u["n"] * 1e3) if u["n"] else 0.0,
            "update_ms_last": u["last"] * 1e3,
            "update_ms_max": u["max"] * 1e3,
            "stored_frames": self.state_size(),
            **self._extra_stats(),
        }

    def state_size(self) -> int:
        """How many frames/keyframes (embedding vectors) the memory holds internally."""
        return 0

    # -- for subclasses
    _needs_embedding = True

    def _reset(self) -> None:
        pass

    def _extra_stats(self) -> dict:
        return {}

    def _add(self, rgb, pose, step, emb) -> None:
        raise NotImplementedError

    def _content(self) -> list[Keyframe]:
        raise NotImplementedError

    def _segments(self) -> list[tuple[str, int, int, int]]:
        return [(k.tier, k.step, k.step, k.step) for k in self._content()]


class NoMemory(Memory):
    """The paper's "w/o" row: nothing is remembered."""

    name = "none"
    _needs_embedding = False

    def _add(self, rgb, pose, step, emb) -> None:
        pass

    def _content(self) -> list[Keyframe]:
        return []


class FullMemory(Memory):
    """The paper's "Full" row: every observation is a keyframe (embedded when there is an encoder,
    so a planner can compare views with the memory)."""

    name = "full"

    @property
    def _needs_embedding(self) -> bool:
        return self.encoder is not None

    def _reset(self) -> None:
        self._kf: list[Keyframe] = []

    def _add(self, rgb, pose, step, emb) -> None:
        self._kf.append(Keyframe(step=step, pose=pose, tier="full", rgb=rgb, embedding=emb))

    def _content(self) -> list[Keyframe]:
        return list(self._kf)

    def state_size(self) -> int:
        return len(self._kf)


# ----------------------------------------------------------------------------------------- global


def select_global(emb, sims, thresholds: dict, n_recent: int, n_medium: int, *, uniform: bool = False,
                  keyframes: bool = True, keyframe_of=None) -> list[tuple[str, int, int, int]]:
    """The paper's global Selective Foveation Memory over frames ``0..len(emb)-1``.

    Walking backwards from the last frame: ``n_recent`` segments at ``tau_r``, then ``n_medium`` at
    ``tau_m``, then everything older at ``tau_d`` (``uniform``: ``tau_r`` everywhere, tier
    "uniform"). Returns ``(tier, first, last, key)`` frame indices, oldest first (``key`` = -1
    when ``keyframes`` is False: only the partition, which depends on ``sims`` alone).
    ``keyframe_of(first, last)``, when given, is used instead of ``first + keyframe_index(emb[first:last + 1])``
    (the global memory memoises it: a segment's frames never change).
    """
    n = len(emb) if emb is not None else len(sims) + 1
    if n == 0:
        return []
    if uniform:
        bounds = [("uniform", a, b) for a, b in segment_bounds(sims, thresholds["tau_r"], 0, n - 1)]
    else:
        bounds = []
        hi = n - 1
        for tier, tau, quota in (("recent", thresholds["tau_r"], n_recent), ("medium", thresholds["tau_m"], n_medium),
                                 ("distant", thresholds["tau_d"], None)):
            if hi < 0:
                break
            segs = segment_bounds(sims, tau, 0, hi) if quota is None else last_segments(sims, tau, hi, quota)
            bounds[:0] = [(tier, a, b) for a, b in segs]
            hi = segs[0][0] - 1
    if not keyframes:
        return [(tier, a, b, -1) for tier, a, b in bounds]
    if keyframe_of is None:
        return [(tier, a, b, a + keyframe_index(emb[a:b + 1])) for tier, a, b in bounds]
    return [(tier, a, b, keyframe_of(a, b)) for tier, a, b in bounds]


class GlobalMemory(Memory):
    """Recomputes the tiered segmentation over the whole history at every update (O(history))."""

    name = "global"

    def __init__(self, encoder=None, *, thresholds=None, n_recent: int = DEFAULT_N_RECENT,
                 n_medium: int = DEFAULT_N_MEDIUM, uniform: bool = False, **kw):
        th = load_thresholds(thresholds, encoder)
        self.tau_r, self.tau_m, self.tau_d = th["tau_r"], th["tau_m"], th["tau_d"]
        self.uniform = bool(uniform)
        if self.uniform:
            self.name = "uniform"
            self.tau_m = self.tau_d = self.tau_r
        self.n_recent = _positive("n_recent", n_recent)
        self.n_medium = _positive("n_medium", n_medium)
        super().__init__(encoder, **kw)

    @property
    def thresholds(self) -> dict:
        return {"tau_r": self.tau_r, "tau_m": self.tau_m, "tau_d": self.tau_d}

    def _reset(self) -> None:
        self._emb: list[np.ndarray] = []
        self._sims: list[float] = []
        self._steps: list[int] = []
        self._poses: list[np.ndarray] = []
        self._rgbs: list = []
        self._cache = None
        # the history as float64 rows (grown in place, not rebuilt from the list every step) and each
        # segment's keyframe, memoised by (first, last): the same numbers the recomputation gives
        self._emb64 = np.zeros((0, 0))
        self._sims64 = np.zeros(0)
        self._keyframe_memo: dict[tuple[int, int], int] = {}

    def _add(self, rgb, pose, step, emb) -> None:
        if self._emb:
            self._sims.append(cosine(self._emb[-1], emb))
        self._emb.append(emb)
        self._steps.append(step)
        self._poses.append(pose)
        self._rgbs.append(rgb)
        n = len(self._emb)
        if n > len(self._emb64) or self._emb64.shape[1] != emb.size:  # grow (doubling): rebuilt from the lists
            self._emb64 = np.zeros((max(64, 2 * n), emb.size))
            self._emb64[:n] = np.asarray(self._emb, np.float64).reshape(n, emb.size)
            self._sims64 = np.zeros(len(self._emb64))
            self._sims64[:n - 1] = self._sims
        else:
            self._emb64[n - 1] = emb
            if n > 1:
                self._sims64[n - 2] = self._sims[-1]
        self._cache = self._select()  # the O(history) recomputation, every step

    def state_size(self) -> int:
        return len(self._emb)

    def _keyframe_of(self, a: int, b: int) -> int:
        k = self._keyframe_memo.get((a, b))
        if k is None:
            k = self._keyframe_memo[(a, b)] = a + keyframe_index(self._emb64[a:b + 1])
        return k

    def _select(self) -> list[tuple[str, int, int, int]]:
        if not self._emb:
            return []
        n = len(self._emb)
        return select_global(self._emb64[:n], self._sims64[:n - 1], self.thresholds, self.n_recent, self.n_medium,
                             uniform=self.uniform, keyframe_of=self._keyframe_of)

    def _content(self) -> list[Keyframe]:
        return [Keyframe(step=self._steps[k], pose=self._poses[k], tier=tier, rgb=self._rgbs[k], embedding=self._emb[k])
                for tier, _s, _e, k in (self._cache or [])]

    def _segments(self):
        return [(tier, self._steps[s], self._steps[e], self._steps[k]) for tier, s, e, k in (self._cache or [])]

    def _extra_stats(self) -> dict:
        if self.uniform:
            return {"thresholds": {"tau": self.tau_r}}
        return {"thresholds": self.thresholds, "n_recent": self.n_recent, "n_medium": self.n_medium}


# ------------------------------------------------------------------------------------ incremental


@dataclass
class _Item:
    """A keyframe (of a segment or of a group of keyframes) with what the next tier needs."""

    step: int
    pose: np.ndarray
    rgb: object
    emb: np.ndarray  # the representative frame's embedding
    total: np.ndarray  # sum of the embeddings of every frame it covers
    count: int  # frames it covers
    first_step: int
    last_step: int
    boundary: float | None  # similarity across the boundary before its first frame (None: the first frame ever)


def _combine(items: list[_Item]) -> _Item:
    """Keyframe of keyframes: the member keyframe nearest the mean of all the frames covered."""
    total = np.sum([it.total for it in items], axis=0)
    count = sum(it.count for it in items)
    mean = total / count
    d = [float(np.linalg.norm(it.emb.astype(np.float64) - mean)) for it in items]
    rep = items[int(np.argmin(d))]
    return _Item(rep.step, rep.pose, rep.rgb, rep.emb, total, count, items[0].first_step, items[-1].last_step,
                 items[0].boundary)


class IncrementalMemory(Memory):
    """The paper's streaming variant with O(1) time and bounded memory per step (see the module doc)."""

    name = "incremental"

    def __init__(self, encoder=None, *, thresholds=None, n_recent: int = DEFAULT_N_RECENT,
                 n_medium: int = DEFAULT_N_MEDIUM, max_segment: int = DEFAULT_MAX_SEGMENT,
                 max_group: int = DEFAULT_MAX_GROUP, max_distant: int = DEFAULT_MAX_DISTANT, **kw):
        th = load_thresholds(thresholds, encoder)
        self.tau_r, self.tau_m, self.tau_d = th["tau_r"], th["tau_m"], th["tau_d"]
        self.n_recent = _positive("n_recent", n_recent)
        self.n_medium = _positive("n_medium", n_medium)
        self.max_segment = _positive("max_segment", max_segment)
        self.max_group = _positive("max_group", max_group)
        self.max_distant = _positive("max_distant", max_distant, minimum=2)
        super().__init__(encoder, **kw)

    @property
    def thresholds(self) -> dict:
        return {"tau_r": self.tau_r, "tau_m": self.tau_m, "tau_d": self.tau_d}

    def _reset(self) -> None:
        # the active segment: its frames (bounded by max_segment) and the similarity before it
        self._active: list[tuple[int, np.ndarray, object, np.ndarray]] = []
        self._active_total = None
        self._active_boundary: float | None = None
        self._recent: deque[_Item] = deque()  # closed segments, capacity n_recent - 1 (+ the active one)
        self._medium_open: list[_Item] = []  # keyframes being grouped by tau_m
        self._medium: deque[_Item] = deque()  # closed medium groups, capacity n_medium - 1 (+ the open one)
        self._distant_open: list[_Item] = []  # medium keyframes being grouped by tau_d
        self._distant: list[_Item] = []  # closed distant groups, at most max_distant
        self._work = 0  # embedding rows touched by the last update (the O(1) bound is tested on it)
        self._merges = 0
        self._forced = 0

    # -- the stream
    def _add(self, rgb, pose, step, emb) -> None:
        self._work = 1
        if self._active:
            s = cosine(self._active[-1][1], emb)  # the last frame of the active segment
            if s > self.tau_r and len(self._active) < self.max_segment:
                self._absorb(step, emb, rgb, pose)
                return
            if s > self.tau_r:
                self._forced += 1
            self._push_recent(self._close_active())
            self._active_boundary = s
        else:
            self._active_boundary = None
        self._active = []
        self._active_total = np.zeros(emb.shape, np.float64)
        self._absorb(step, emb, rgb, pose)

    def _absorb(self, step, emb, rgb, pose) -> None:
        self._active.append((step, emb, rgb, pose))
        self._active_total += emb

    def _close_active(self, count_work: bool = True) -> _Item:
        emb = np.asarray([f[1] for f in self._active], np.float64)
        if count_work:
            self._work += len(self._active)
        k = keyframe_index(emb)
        step, e, rgb, pose = self._active[k]
        return _Item(step, pose, rgb, e, self._active_total.copy(), len(self._active), self._active[0][0],
                     self._active[-1][0], self._active_boundary)

    def _push_recent(self, item: _Item) -> None:
        self._recent.append(item)
        if len(self._recent) > self.n_recent - 1:
            self._group(self._recent.popleft(), self._medium_open, self._medium, self.tau_m, "medium")

    def _group(self, item: _Item, open_: list[_Item], closed, tau: float, tier: str) -> None:
        """Add ``item`` to a tier's open group, or close the group and start a new one with it."""
        joins = (open_ and item.boundary is not None and item.boundary > tau and len(open_) < self.max_group)
        if open_ and not joins:
            if item.boundary is not None and item.boundary > tau:
                self._forced += 1
            rep = _combine(open_)
            self._work += len(open_)
            open_.clear()
            if tier == "medium":
                self._medium.append(rep)
                if len(self._medium) > self.n_medium - 1:
                    self._group(self._medium.popleft(), self._distant_open, self._distant, self.tau_d, "distant")
            else:
                self._distant.append(rep)
                if len(self._distant) > self.max_distant:
                    self._merge_distant()
        open_.append(item)

    def _merge_distant(self) -> None:
        """Merge the two adjacent distant keyframes across the weakest boundary (highest similarity)."""
        sims = [it.boundary if it.boundary is not None else -np.inf for it in self._distant[1:]]
        j = int(np.argmax(sims)) + 1
        self._distant[j - 1:j + 1] = [_combine(self._distant[j - 1:j + 1])]
        self._work += 2 + len(self._distant)
        self._merges += 1

    # -- reading it out
    def _items(self) -> list[tuple[str, _Item]]:
        out: list[tuple[str, _Item]] = [("distant", it) for it in self._distant]
        if self._distant_open:
            out.append(("distant", _combine(self._distant_open)))
        out += [("medium", it) for it in self._medium]
        if self._medium_open:
            out.append(("medium", _combine(self._medium_open)))
        out += [("recent", it) for it in self._recent]
        if self._active:
            out.append(("recent", self._close_active(count_work=False)))
        return out

    def _content(self) -> list[Keyframe]:
        return [Keyframe(step=it.step, pose=it.pose, tier=tier, rgb=it.rgb, embedding=it.emb)
                for tier, it in self._items()]

    def _segments(self):
        return [(tier, it.first_step, it.last_step, it.step) for tier, it in self._items()]

    def state_size(self) -> int:
        return (len(self._active) + len(self._recent) + len(self._medium_open) + len(self._medium)
                + len(self._distant_open) + len(self._distant))

    @property
    def last_update_work(self) -> int:
        """Embedding rows the last :meth:`add` touched (bounded by a constant: the O(1) claim)."""
        return self._work

    def state_bound(self) -> int:
        """The most embeddings :meth:`state_size` can ever reach, whatever the stream."""
        return (self.max_segment + (self.n_recent - 1) + self.max_group + (self.n_medium - 1) + self.max_group
                + self.max_distant)

    def _extra_stats(self) -> dict:
        return {"thresholds": self.thresholds, "n_recent": self.n_recent, "n_medium": self.n_medium,
                "max_distant": self.max_distant, "last_update_work": self._work, "distant_merges": self._merges,
                "forced_boundaries": self._forced, "state_bound": self.state_bound()}


def _positive(name: str, v, minimum: int = 1) -> int:
    try:
        iv = int(v)
    except (TypeError, ValueError):
        raise UserError(f"memory option {name} must be an integer, got {v!r}") from None
    if iv < minimum or iv != v:
        raise UserError(f"memory option {name} must be an integer >= {minimum}, got {v!r}")
    return iv


# ---------------------------------------------------------------------------------------- factory


def make_memory(kind: str, encoder=None, **opts) -> Memory:
    """A memory of ``kind`` (none | full | uniform | global | incremental).

    ``encoder``: what embeds observations (:func:`imaginenav_eval.agent.encoders.make_encoder`; not
    needed by ``none``/``full``, nor when every ``add`` passes ``embedding=``). Options:
    ``thresholds`` (dict, calibration JSON path, or "auto"), ``n_recent``, ``n_medium``
    (global/incremental), ``max_segment``, ``max_group``, ``max_distant`` (incremental),
    ``keep_history``, ``keep_rgb``.
    """
    common = {k: opts.pop(k) for k in ("keep_history", "keep_rgb") if k in opts}
    v = choose_variant(MEMORIES, kind, "--memory")
    extra = sorted(set(opts) - set(_MEMORY_OPTIONS[kind]))
    if extra:
        raise UserError(f"memory {kind!r} takes no option {', '.join(extra)}")
    return v.factory(encoder, **opts, **common)


def parse_thresholds(text: str) -> dict:
    """``"tau_r,tau_m,tau_d"`` -> the memory's thresholds dict (one-line error otherwise)."""
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(-1.0 <= v <= 1.0 for v in vals):
        raise UserError(f"--memory-thresholds {text!r}: expected tau_r,tau_m,tau_d (cosine similarities in -1..1) "
                        "or a JSON file from `imaginenav memory calibrate`")
    return {"tau_r": vals[0], "tau_m": vals[1], "tau_d": vals[2]}


def thresholds_option(value: str | None) -> str | None:
    """The CLI's ``--memory-thresholds``: ``paper`` / None, ``R,M,D``, or a calibration JSON file, as the
    ``R,M,D`` string the spec keeps."""
    if value is None or value == "paper":
        return None
    if Path(value).is_file():
        t = load_thresholds(Path(value))
        value = f"{t['tau_r']:.6g},{t['tau_m']:.6g},{t['tau_d']:.6g}"
    elif "," not in value:
        raise UserError(f"--memory-thresholds {value}: no such file (give tau_r,tau_m,tau_d, paper, or a JSON file "
                        "from `imaginenav memory calibrate`)")
    parse_thresholds(value)
    return value


def _uniform_memory(encoder=None, **opts) -> GlobalMemory:
    return GlobalMemory(encoder, uniform=True, **opts)


def _thresholds(spec) -> dict:
    """``--memory-thresholds`` of the run (absent: the paper's)."""
    if not spec.memory_thresholds:
        return {}
    return {"thresholds": parse_thresholds(spec.memory_thresholds)}


# the family's table (see :class:`imaginenav_eval.agent.types.Variant`); all take the memory encoder
MEMORIES = {
    "none": Variant(NoMemory, "no memory (the w/o row)", needs=("encoder",)),
    "full": Variant(FullMemory, "every frame", needs=("encoder",)),
    "uniform": Variant(_uniform_memory, "tau_r everywhere", spec_options=_thresholds, needs=("encoder",)),
    "global": Variant(GlobalMemory, "Selective Foveation Memory, tau_r / tau_m / tau_d walking back from now",
                      spec_options=_thresholds, needs=("encoder",)),
    "incremental": Variant(IncrementalMemory, "the paper's O(1) streaming variant", spec_options=_thresholds,
                           needs=("encoder",)),
}
_MEMORY_OPTIONS = {"none": (), "full": (), "uniform": ("thresholds",), "global": ("thresholds", "n_recent", "n_medium"),
                   "incremental": ("thresholds", "n_recent", "n_medium", "max_segment", "max_group", "max_distant")}
