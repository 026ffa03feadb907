"""The global memory's faster bookkeeping (a growing float64 history, memoised keyframes, only the recent and
medium tiers' last segments listed) gives exactly the segmentation the plain recomputation gives."""

import numpy as np
import pytest

from imaginenav_eval.agent.memory import (
    consecutive_similarities,
    keyframe_index,
    last_segments,
    make_memory,
    segment_bounds,
)


def _walk(n, seed=0):
    """Unit embeddings whose consecutive similarities spread over 0.5..0.97 (every threshold cuts somewhere)."""
    rng = np.random.default_rng(seed)
    e = rng.normal(size=64)
    e /= np.linalg.norm(e)
    out = []
    for _ in range(n):
        d = rng.normal(size=64)
        d -= d @ e * e
        d /= np.linalg.norm(d)
        c = rng.uniform(0.5, 0.97)
        e = c * e + np.sqrt(1 - c * c) * d
        out.append(e.astype(np.float32))
    return out


def _plain(emb, sims, th, n_recent, n_medium, uniform):
    """The segmentation recomputed from scratch (the previous code's way)."""
    if uniform:
        return [("uniform", a, b, a + keyframe_index(emb[a:b + 1])) for a, b in
                segment_bounds(sims, th["tau_r"], 0, len(emb) - 1)]
    out, hi = [], len(emb) - 1
    for tier, tau, quota in (("recent", th["tau_r"], n_recent), ("medium", th["tau_m"], n_medium),
                             ("distant", th["tau_d"], None)):
        if hi < 0:
            break
        segs = segment_bounds(sims, tau, 0, hi)
        segs = segs[-quota:] if quota else segs
        out[:0] = [(tier, a, b, a + keyframe_index(emb[a:b + 1])) for a, b in segs]
        hi = segs[0][0] - 1
    return out


def test_last_segments_are_the_tail_of_all_segments():
    sims = consecutive_similarities(np.stack(_walk(200)).astype(np.float64))
    for hi in range(0, 200, 7):
        for tau in (0.6, 0.8, 0.95):
            for quota in (1, 3, 8, 500):
                assert last_segments(sims, tau, hi, quota) == segment_bounds(sims, tau, 0, hi)[-quota:]


@pytest.mark.parametrize("kind", ["global", "uniform"])
def test_every_update_gives_the_plain_recomputations_segments(kind):
    mem = make_memory(kind, thresholds={"tau_r": 0.8, "tau_m": 0.73, "tau_d": 0.6})
    embs = _walk(300, seed=1)
    for i, e in enumerate(embs):
        mem.add(None, np.zeros(3), i + 1, embedding=e)
        emb = np.asarray(embs[:i + 1], np.float64)
        sims = np.asarray(mem._sims, np.float64)  # the similarities the memory computed, as before
        want = _plain(emb, sims, mem.thresholds, mem.n_recent, mem.n_medium, kind == "uniform")
        assert mem._cache == want, i
    assert len(mem.keyframes()) > 10  # enough segments for the tiers to matter
