"""Threshold calibration of the Selective Foveation Memory: tau_r, tau_m, tau_d fitted for one encoder.

The paper set 0.8 / 0.73 / 0.6 for DINOv2; another encoder's similarities live on another scale.
:func:`fit_thresholds` fits the three thresholds to the paper's keyframe density from a stream of
consecutive-frame similarities (its docstring gives the objective); ``imaginenav memory calibrate``
(:mod:`imaginenav_eval.agent.memory_commands`) feeds it recorded trajectories and writes the JSON
that :func:`imaginenav_eval.agent.memory.load_thresholds` reads. The memory itself is
:mod:`imaginenav_eval.agent.memory`.
"""

from __future__ import annotations

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.memory import DEFAULT_N_MEDIUM, DEFAULT_N_RECENT, select_global

# The paper's memory table (HM3D ObjectNav, DINOv2): "Full" keeps 122.3 frames on average (so the
# average episode is 122.3 frames long), "Uniform" (0.8 everywhere) 58.3 keyframes, "Selective" 21.8.
PAPER_EPISODE_FRAMES = 122.3
PAPER_UNIFORM_KEYFRAMES = 58.3
PAPER_SELECTIVE_KEYFRAMES = 21.8


def threshold_for_rate(sorted_sims: np.ndarray, rate: float) -> float:
    """The threshold at which a fraction ``rate`` of the (sorted) consecutive similarities are
    boundaries (``s <= tau``): the midpoint between the k-th and (k+1)-th smallest, k = round(rate*n)."""
    n = len(sorted_sims)
    k = int(round(float(np.clip(rate, 0.0, 1.0)) * n))
    if k <= 0:
        return float(max(-1.0, sorted_sims[0] - 1e-6))
    if k >= n:
        return float(min(1.0, sorted_sims[-1]))
    return float(0.5 * (sorted_sims[k - 1] + sorted_sims[k]))


def boundary_rate(sims: np.ndarray, tau: float) -> float:
    """Fraction of consecutive similarities that end a segment at ``tau`` (``s <= tau``)."""
    return float(np.mean(np.asarray(sims) <= tau)) if len(sims) else 0.0


def windows_of(sim_stream: np.ndarray, frames: int) -> list[np.ndarray]:
    """Non-overlapping windows of ``frames`` frames (``frames - 1`` similarities) of one stream."""
    step = frames - 1
    return [sim_stream[i:i + step] for i in range(0, len(sim_stream) - step + 1, frames)]


def tier_counts(sims: np.ndarray, thresholds: dict, n_recent: int, n_medium: int) -> dict:
    """Keyframes per tier of the global memory at the end of a stream (from its similarities alone)."""
    out = {"recent": 0, "medium": 0, "distant": 0}
    frames = {"recent": 0, "medium": 0, "distant": 0}
    for tier, a, b, _ in select_global(None, np.asarray(sims), thresholds, n_recent, n_medium, keyframes=False):
        out[tier] += 1
        frames[tier] += b - a + 1
    return {"keyframes": out, "frames": frames}


def fit_thresholds(sim_stream: np.ndarray, *, n_recent: int = DEFAULT_N_RECENT, n_medium: int = DEFAULT_N_MEDIUM,
                   episode_frames: float = PAPER_EPISODE_FRAMES, uniform_keyframes: float = PAPER_UNIFORM_KEYFRAMES,
                   target_keyframes: float = PAPER_SELECTIVE_KEYFRAMES) -> dict:
    """Fit ``tau_r``, ``tau_m``, ``tau_d`` for one encoder to the paper's keyframe density.

    ``sim_stream``: the consecutive-frame similarities of recorded trajectories played one after
    another (the similarity across each episode join included: a change of house is a real scene
    change). The objective, in three parts:

    1. ``tau_r``: the uniform memory at ``tau_r`` keeps ``uniform_keyframes`` per ``episode_frames``
       frames, i.e. a boundary rate ``b_r = (U - 1) / (L - 1)`` (the paper's Uniform row: 58.3 of
       122.3) - the ``b_r`` quantile of the similarities.
    2. Tier densities fall geometrically, ``b_m = q * b_r`` and ``b_d = q^2 * b_r`` with ``0 < q < 1``
       (so recent is denser than medium, denser than distant), each threshold the matching quantile.
    3. ``q``: the global memory (``n_recent``, ``n_medium``) holds ``target_keyframes`` on average at
       the end of windows of ``round(episode_frames)`` frames cut from the stream (the paper's
       Selective row: 21.8 keyframes over its 122.3-frame average episode); bisection on ``q``.
    """
    sims = np.asarray(sim_stream, np.float64)
    L = float(episode_frames)
    frames = int(round(L))
    wins = windows_of(sims, frames)
    if not wins:
        raise UserError(f"trajectories: {len(sims) + 1} frames in all, fewer than one window of {frames} "
                        "(--episode-frames); record more or longer episodes")
    if not 1.0 <= uniform_keyframes <= L:
        raise UserError(f"--uniform-keyframes {uniform_keyframes} must lie in [1, --episode-frames {L}]")
    if not n_recent + n_medium < target_keyframes < uniform_keyframes:
        raise UserError(f"--target-keyframes {target_keyframes} must exceed n_recent + n_medium "
                        f"({n_recent + n_medium}) and be below --uniform-keyframes {uniform_keyframes}")
    srt = np.sort(sims)
    b_r = (uniform_keyframes - 1.0) / (L - 1.0)
    tau_r = threshold_for_rate(srt, b_r)

    def thresholds_for(q: float) -> dict:
        tm = min(tau_r, threshold_for_rate(srt, q * b_r))
        td = min(tm, threshold_for_rate(srt, q * q * b_r))
        return {"tau_r": tau_r, "tau_m": tm, "tau_d": td}

    def mean_keyframes(q: float) -> float:
        th = thresholds_for(q)
        return float(np.mean([sum(tier_counts(w, th, n_recent, n_medium)["keyframes"].values()) for w in wins]))

    lo, hi = 1e-4, 1.0
    k_lo, k_hi = mean_keyframes(lo), mean_keyframes(hi)
    if k_lo > target_keyframes:
        raise UserError(f"--target-keyframes {target_keyframes}: even the sparsest tiers keep {k_lo:.1f} keyframes "
                        "per window (lower --n-recent / --n-medium)")
    if k_hi < target_keyframes:
        raise UserError(f"--target-keyframes {target_keyframes}: the densest tiers keep only {k_hi:.1f} keyframes per "
                        "window (raise --n-recent / --n-medium or --uniform-keyframes)")
    for _ in range(40):  # mean_keyframes grows with q (a step function: quantiles of finite data)
        mid = 0.5 * (lo + hi)
        if mean_keyframes(mid) < target_keyframes:
            lo = mid
        else:
            hi = mid
    q = lo if abs(mean_keyframes(lo) - target_keyframes) <= abs(mean_keyframes(hi) - target_keyframes) else hi
    th = thresholds_for(q)
    per = [tier_counts(w, th, n_recent, n_medium) for w in wins]
    kf = {t: float(np.mean([p["keyframes"][t] for p in per])) for t in ("recent", "medium", "distant")}
    fr = {t: float(np.mean([p["frames"][t] for p in per])) for t in ("recent", "medium", "distant")}
    uni = float(np.mean([1 + np.sum(w <= tau_r) for w in wins]))
    return {
        "thresholds": {k: round(v, 6) for k, v in th.items()},
        "q": q,
        "target_boundary_rates": {"tau_r": b_r, "tau_m": q * b_r, "tau_d": q * q * b_r},
        "measured_boundary_rates": {k: boundary_rate(sims, v) for k, v in th.items()},
        "windows": {"frames": frames, "count": len(wins), "mean_keyframes": sum(kf.values()),
                    "mean_keyframes_per_tier": kf, "mean_frames_per_tier": fr,
                    "frames_per_keyframe": {t: (fr[t] / kf[t] if kf[t] else None) for t in kf},
                    "uniform_keyframes_at_tau_r": uni},
    }
