"""``imaginenav bench train``: training and inference speed (never run in tests).

Where2Imagine (ResNet-18, AdamW, one optimisation step = forward + backward + update):

* samples/s fed in-memory uint8 tensors (the compute ceiling);
* samples/s fed by the real DataLoader over the pair dataset (PNG decode + augmentation in
  ``workers`` processes), and its ratio to the in-memory figure (goal >= 0.95: the loader is
  never the bottleneck);
* the loader's own decode + augment rate, in one process (pairs/s per worker) and with the workers;
* the agent's 6-view panorama through :class:`Where2ImaginePredictor` in one batch: latency on one core.

PointNav (the policy of :mod:`imaginenav_train.pointnav`, through its public API): frames/s of one
optimisation step over (B episodes x T steps) sequences fed in-memory, and, with ``pointnav_data``,
the trajectory loader's frames/s and training fed batches made from the loaded episodes.
"""

from __future__ import annotations

import statistics
import time

import numpy as np


def _steps_per_s(step, n: int, warm: int = 3) -> float:
    for _ in range(warm):
        step()
    t = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t)


def _w2i_in_memory(image_size, batch_size, steps):
    import torch

    from imaginenav_train.models import build_where2imagine
    from imaginenav_train.where2imagine import _normalise

    torch.manual_seed(0)
    m = build_where2imagine({})
    m.train()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    x = torch.randint(0, 256, (batch_size, 3, image_size, image_size), dtype=torch.uint8)
    z = torch.randn(batch_size, 3)

    def step(x=x, z=z):
        loss = ((m(_normalise(x, False)) - z) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return m, opt, step, _steps_per_s(step, steps) * batch_size


def _w2i_loader(data, image_size, batch_size, steps, workers, model, opt):
    import torch

    from imaginenav_train.where2imagine import PairTorchDataset, _normalise, load_pair_data, make_loader

    d = load_pair_data(data)
    ds = PairTorchDataset(d.train, image_size, d.target_mean, d.target_std, augment=True, seed=0)
    need = (steps + 3) * batch_size
    if len(ds) < need:
        steps = max(1, len(ds) // batch_size - 3)
    sampler = torch.utils.data.RandomSampler(ds, generator=torch.Generator().manual_seed(0))
    loader = make_loader(ds, batch_size, sampler=sampler, workers=workers, drop_last=True)
    it = iter(loader)

    def step():
        x, z = next(it)
        loss = ((model(_normalise(x, False)) - z) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    rate = _steps_per_s(step, steps) * batch_size
    del it
    # the loader alone: one process (per-worker rate), then with the workers
    n = min(len(ds), 1024)
    t = time.perf_counter()
    for i in range(n):
        ds[i]
    one = n / (time.perf_counter() - t)
    multi = None
    if workers:
        loader = make_loader(ds, batch_size, sampler=sampler, workers=workers, drop_last=True)
        it = iter(loader)
        next(it)  # worker start-up is not decoding
        k, t = 0, time.perf_counter()
        for x, _ in it:
            k += len(x)
            if k >= n:
                break
        multi = k / (time.perf_counter() - t)
    return {"pairs": len(ds), "stored_size": list(d.train.size), "loader_samples_per_s": rate,
            "decode_pairs_per_s_one_worker": one, "decode_pairs_per_s_all_workers": multi}


def _panorama_latency(image_size: int, checkpoint=None, repeats: int = 20) -> dict:
    import torch

    from imaginenav_train.inference import Where2ImaginePredictor
    from imaginenav_train.models import build_where2imagine

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if checkpoint is not None:
            p = Where2ImaginePredictor.from_checkpoint(checkpoint)
        else:
            p = Where2ImaginePredictor(build_where2imagine({}), {"input_size": image_size})
        views = np.random.default_rng(0).integers(0, 256, (6, 128, 128, 3), dtype=np.uint8)
        for _ in range(3):
            p.predict(views)
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            p.predict(views)
            ts.append(time.perf_counter() - t)
    finally:
        torch.set_num_threads(old)
    return {"input_size": p.input_size, "views": 6, "median_ms": 1000 * statistics.median(ts),
            "min_ms": 1000 * min(ts), "checkpoint": str(checkpoint) if checkpoint else None}


def _pointnav(steps: int, pointnav_data, log) -> dict | None:
    try:
        from imaginenav_train import pointnav as pn
    except ImportError as exc:  # the PointNav trainer is another module; report its absence
        return {"skipped": f"imaginenav_train.pointnav not importable ({exc})"}
    import torch

    torch.manual_seed(0)
    cfg = dict(pn.DEFAULT_MODEL)
    model = pn.build_policy(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    B, T, S = 16, 32, int(cfg["depth_size"])
    rng = np.random.default_rng(0)

    def step_on(depth, goal, prev, label):
        logits, _ = model(depth, goal, prev)
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, pn.NUM_OUTPUTS), label.reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    mem = (torch.from_numpy(rng.integers(0, 256, (B, T, S, S), dtype=np.uint8)),
           torch.from_numpy(rng.standard_normal((B, T, pn.GOAL_FEATURES)).astype(np.float32)),
           torch.from_numpy(rng.integers(0, 5, (B, T))), torch.from_numpy(rng.integers(0, 4, (B, T))))
    res = {"batch": f"{B} episodes x {T} steps, depth {S}x{S}",
           "train_frames_per_s_in_memory": _steps_per_s(lambda: step_on(*mem), steps) * B * T}
    if pointnav_data is not None:
        t = time.perf_counter()
        data = pn.load_pointnav_data(pointnav_data, depth_size=S, max_episodes=40, progress=False)
        secs = time.perf_counter() - t
        res["loader_frames_per_s"] = data.source["frames"] / secs
        eps = list(range(data.num_episodes))
        batches = pn.epoch_batches(np.diff(data.offsets), eps, B, 0, 0)

        i = [0]  # the next batch (real_step's counter)

        def real_step():
            e, f = batches[i[0] % len(batches)]
            i[0] += 1
            depth, goal, prev, label, mask = pn.make_batch(data, e, f)  # padded to the longest; first T steps used
            step_on(*(torch.from_numpy(np.ascontiguousarray(a)) for a in (depth[:, :T], goal[:, :T], prev[:, :T],
                                                                         label[:, :T])))

        n_real = _steps_per_s(real_step, steps)
        res["train_frames_per_s_real_batches"] = n_real * B * T
        res["ratio_real_to_in_memory"] = res["train_frames_per_s_real_batches"] / res["train_frames_per_s_in_memory"]
    return res


def run_bench(*, data, image_size=128, batch_size=32, steps=20, workers=2, threads=2, pointnav_data=None,
              checkpoint=None, log=print) -> dict:
    import torch

    from imaginenav_train.where2imagine import load_pair_data

    load_pair_data(data)  # fail early, before minutes of timing, on a bad --data
    torch.set_num_threads(threads)
    log(f"bench train: Where2Imagine ResNet-18 at {image_size}x{image_size}, batch {batch_size}, {threads} threads")
    model, opt, _, mem = _w2i_in_memory(image_size, batch_size, steps)
    log(f"  in-memory: {mem:.1f} samples/s")
    real = _w2i_loader(data, image_size, batch_size, steps, workers, model, opt)
    log(f"  real loader ({workers} workers): {real['loader_samples_per_s']:.1f} samples/s")
    pano = _panorama_latency(image_size, checkpoint)
    log(f"  panorama (6 views, 1 core): {pano['median_ms']:.1f} ms")
    torch.set_num_threads(threads)
    pn = _pointnav(steps, pointnav_data, log)
    return {
        "where2imagine": {
            "image_size": image_size, "batch_size": batch_size, "threads": threads, "workers": workers,
            "train_samples_per_s_in_memory": mem, **real,
            "ratio_loader_to_in_memory": real["loader_samples_per_s"] / mem,
        },
        "panorama_inference": pano,
        "pointnav": pn,
        "data": str(data),
    }


def format_table(res: dict) -> str:
    w, p, n = res["where2imagine"], res["panorama_inference"], res["pointnav"] or {}
    rows = [
        ("Where2Imagine train, in-memory tensors", f"{w['train_samples_per_s_in_memory']:.1f} samples/s"),
        ("Where2Imagine train, real loader", f"{w['loader_samples_per_s']:.1f} samples/s ({w['workers']} workers)"),
        ("  ratio loader / in-memory", f"{w['ratio_loader_to_in_memory']:.2f}"),
        ("  loader decode + augment, one worker", f"{w['decode_pairs_per_s_one_worker']:.0f} pairs/s"),
    ]
    if w.get("decode_pairs_per_s_all_workers"):
        rows.append((f"  loader decode + augment, {w['workers']} workers",
                     f"{w['decode_pairs_per_s_all_workers']:.0f} pairs/s"))
    rows.append((f"panorama: 6 views at {p['input_size']}x{p['input_size']}, one core",
                 f"{p['median_ms']:.1f} ms (median)"))
    if "skipped" in n:
        rows.append(("PointNav", n["skipped"]))
    elif n:
        rows.append((f"PointNav train, in-memory ({n['batch']})", f"{n['train_frames_per_s_in_memory']:.0f} frames/s"))
        if "loader_frames_per_s" in n:
            rows.append(("PointNav trajectory loader", f"{n['loader_frames_per_s']:.0f} frames/s"))
            rows.append(("PointNav train, batches from loaded episodes",
                         f"{n['train_frames_per_s_real_batches']:.0f} frames/s "
                         f"(ratio {n['ratio_real_to_in_memory']:.2f})"))
    width = max(len(r[0]) for r in rows)
    head = (f"bench train ({w['threads']} torch threads, ResNet-18 {w['image_size']}x{w['image_size']}, "
            f"batch {w['batch_size']}, data {res['data']})")
    return "\n".join([head] + [f"  {a.ljust(width)}  {b}" for a, b in rows])
