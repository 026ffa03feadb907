"""Memory update speed for ``imaginenav bench agent``: per-step latency against history length.

One update = ``mem.add(rgb, pose, step, embedding=e)``: everything the memory does with a new
observation (``global`` recomputes its tiers over the whole history there). Reading the memory out
(``mem.keyframes()``, once per planning cycle in the agent) is timed on its own (``read_ms``). The
embedding is given, so the encoder's cost is measured separately (``embed_ms``). The stream: 512-d
unit embeddings (the size of the Where2Imagine features) whose consecutive cosine similarities
follow Beta(8, 2) - a distribution for which ``imaginenav memory calibrate`` fits thresholds close
to the paper's (0.81 / 0.69 / 0.60), so the paper's thresholds give a paper-like keyframe density.
Latency at step k is the median over ``repeats`` streams of the updates at steps k-5..k+5, in
wall-clock time and in the thread's CPU time (which other processes on a busy machine do not
inflate). Measured on one core; never asserted in tests.
"""

from __future__ import annotations

import gc
import time

import numpy as np

DIM = 512


def _stream(n: int, seed: int, dim: int = DIM) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sims = rng.beta(8.0, 2.0, size=n - 1)
    f = rng.normal(size=dim)
    f /= np.linalg.norm(f)
    out = np.empty((n, dim), np.float32)
    out[0] = f
    for i, c in enumerate(sims, start=1):
        u = rng.normal(size=dim)
        u -= u.dot(f) * f
        u /= np.linalg.norm(u)
        f = c * f + np.sqrt(1.0 - c * c) * u
        f /= np.linalg.norm(f)
        out[i] = f
    return out


def _latencies(kind: str, streams, rgb, **opts) -> dict[str, np.ndarray]:
    """Seconds per step, each (repeats, steps): ``update`` / ``update_cpu`` (wall clock / this
    thread's CPU time, which a busy machine's other processes do not inflate) and ``read``."""
    from imaginenav_eval.agent.memory import make_memory

    n = streams[0].shape[0]
    out = {k: np.empty((len(streams), n)) for k in ("update", "update_cpu", "read")}
    pose = np.zeros(3)
    clock, cpu = time.perf_counter, time.thread_time
    for r, emb in enumerate(streams):
        mem = make_memory(kind, **opts)
        gc.collect()
        gc.disable()
        try:
            for i in range(n):
                t0, c0 = clock(), cpu()
                mem.add(rgb, pose, i, embedding=emb[i])
                t1, c1 = clock(), cpu()
                mem.keyframes()
                t2 = clock()
                out["update"][r, i] = t1 - t0
                out["update_cpu"][r, i] = c1 - c0
                out["read"][r, i] = t2 - t1
        finally:
            gc.enable()
    return out


def bench_memory(steps=(50, 500), repeats: int = 10, seed: int = 0, size: int = 128, w2i=None,
                 kinds=("incremental", "global", "uniform"), pin: bool = True) -> dict:
    """Per-step memory update latency (ms) at each of ``steps``, per memory kind, on one core.

    Returns ``{"kinds": {kind: {"latency_ms": {step: ms}, "ratio": last/first, "keyframes": n}},
    "embed_ms": {"stats": ms, "w2i": ms (when ``w2i`` names a checkpoint)}, ...}``.
    """
    from contextlib import nullcontext

    from imaginenav_eval.agent.encoders import make_encoder
    from imaginenav_eval.sim.bench import one_core

    steps = sorted(int(s) for s in steps)
    n = steps[-1] + 6
    streams = [_stream(n, seed + r) for r in range(repeats)]
    rgb = np.zeros((size, size, 3), np.uint8)
    out: dict = {"what": "memory update = add(embedding given); read-out = keyframes(); median over steps k-5..k+5 "
                         f"of {repeats} streams of {DIM}-d embeddings, Beta(8,2) consecutive similarities, "
                         "paper thresholds, N_r = N_m = 8",
                 "steps": steps, "repeats": repeats, "kinds": {}}
    with (one_core() if pin else nullcontext()) as core:
        out["core"] = core
        for kind in kinds:
            _latencies(kind, streams[:1], rgb)  # warm-up (imports, allocator, caches)
            lat = _latencies(kind, streams, rgb)

            def at(key):
                return {s: float(np.median(lat[key][:, max(0, s - 5):min(n, s + 6)]) * 1e3) for s in steps}

            per, per_cpu, per_read = at("update"), at("update_cpu"), at("read")
            from imaginenav_eval.agent.memory import make_memory

            mem = make_memory(kind)
            for i in range(n):
                mem.add(None, np.zeros(3), i, embedding=streams[0][i])
            out["kinds"][kind] = {"latency_ms": per, "ratio": per[steps[-1]] / per[steps[0]],
                                  "cpu_ms": per_cpu, "cpu_ratio": per_cpu[steps[-1]] / per_cpu[steps[0]],
                                  "read_ms": per_read,
                                  "keyframes_at_end": len(mem.keyframes()), "stored_frames": mem.state_size()}
        rng = np.random.default_rng(seed)
        frames = rng.integers(0, 256, size=(32, size, size, 3), dtype=np.uint8)
        enc = make_encoder("stats")
        enc.embed(frames[:2])
        t0 = time.perf_counter()
        for f in frames:
            enc.embed(f[None])
        out["embed_ms"] = {"stats": (time.perf_counter() - t0) / len(frames) * 1e3}
        if w2i is not None:
            import torch

            torch.set_num_threads(1)
            enc = make_encoder(f"w2i:{w2i}")
            enc.embed(frames[:2])
            t0 = time.perf_counter()
            for f in frames[:16]:
                enc.embed(f[None])
            out["embed_ms"]["w2i"] = (time.perf_counter() - t0) / 16 * 1e3
    return out


def format_memory_bench(res: dict) -> str:
    s0, s1 = res["steps"][0], res["steps"][-1]
    lines = [f"memory update per step (one core; {res['what']})"]
    for kind, r in res["kinds"].items():
        lines.append(f"  {kind:12s} step {s0}: {r['latency_ms'][s0]:.3f} ms   "
                     f"step {s1}: {r['latency_ms'][s1]:.3f} ms   "
                     f"ratio {r['ratio']:.2f}   (CPU time {r['cpu_ms'][s0]:.3f} / {r['cpu_ms'][s1]:.3f} ms, "
                     f"ratio {r['cpu_ratio']:.2f})   read-out {r['read_ms'][s0]:.3f} / {r['read_ms'][s1]:.3f} ms   "
                     f"[{r['keyframes_at_end']} keyframes, {r['stored_frames']} stored]")
    lines.append("  embedding per frame: " + ", ".join(f"{k} {v:.2f} ms" for k, v in res["embed_ms"].items()))
    return "\n".join(lines)


if __name__ == "__main__":  # python -m imaginenav_eval.agent.memory_bench
    import json
    import sys

    r = bench_memory()
    print(format_memory_bench(r))
    if "--json" in sys.argv:
        print(json.dumps(r, indent=2))
