"""``imaginenav bench train``: training and inference speed (never run in tests).

Where2Imagine (ResNet-18, AdamW, MSE; one optimisation step = make the batch + forward + backward +
update), on the pair dataset at the given input size and batch (defaults: the quickstart's 64 px,
batch 64, no loader workers):

* the **previous** training path, frozen here as it was before issue #16 (every pair's PNG decoded and
  augmented on its own in a DataLoader, default collation, NCHW model, AdamW's default for-loop update)
  and the **current** one of :mod:`imaginenav_train.where2imagine` (images decoded once into the cache,
  whole batches augmented at once, :func:`~imaginenav_train.models.cpu_training_layout` on CPU, fused
  AdamW), interleaved step by step in one process (a step of one, a step of the other, in alternating
  order), in rounds: samples/s of each (median over the rounds), their ratio, and where a step's time
  goes (data, forward incl. loss, backward, optimizer);
* the current model fed in-memory uint8 tensors (the compute ceiling) and the real path's ratio to it;
* the loaders alone in one process: the previous per-pair decode + augment (pairs/s per worker; also
  with ``workers`` processes when there are some) and the current batch making from the cache;
* the agent's 6-view panorama through :class:`Where2ImaginePredictor` in one batch: latency on one core.

Both paths run under this process's OpenMP wait policy (``train where2imagine`` and this command set
``OMP_WAIT_POLICY=PASSIVE`` unless it is set; the previous command left libgomp's default spinning), so
the ratio here is the code's; the command-level difference shows in end-to-end runs of the two versions.

PointNav (the policy of :mod:`imaginenav_train.pointnav`, through its public API): frames/s of one
optimisation step over (B episodes x T steps) sequences fed in-memory, and, with ``pointnav_data``,
the trajectory loader's frames/s and training fed batches made from the loaded episodes.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

PHASES = ("data", "forward", "backward", "optimizer")


def _steps_per_s(step, n: int, warm: int = 3) -> float:
    for _ in range(warm):
        step()
    t = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t)


# ------------------------------------------------------------------ the previous path, frozen (issue #16)


_PREV_CROP_MIN, _PREV_JITTER = 0.9, 0.2


def _prev_crop_resize(rgb, size, rng):
    import cv2

    h, w = rgb.shape[:2]
    if rng is not None:
        s = rng.uniform(_PREV_CROP_MIN, 1.0)
        ch, cw = max(1, int(round(h * s))), max(1, int(round(w * s)))
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        rgb = rgb[y0:y0 + ch, x0:x0 + cw]
    if rgb.shape[0] == size and rgb.shape[1] == size:
        return np.ascontiguousarray(rgb)
    interp = cv2.INTER_AREA if rgb.shape[0] >= size else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(rgb), (size, size), interpolation=interp)


def _prev_colour_jitter(rgb, rng, amount=_PREV_JITTER):
    x = rgb.astype(np.float32)
    b, c, s = rng.uniform(1 - amount, 1 + amount, size=3)
    x *= b
    x = (x - x.mean()) * c + x.mean()
    grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = (x - grey[..., None]) * s + grey[..., None]
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


class _PreviousPairDataset:
    """The per-pair torch Dataset as it was: decode the PNG, flip/crop/jitter with a per-sample generator."""

    def __init__(self, split, size, mean, std, seed=0):
        self.split, self.size, self.seed, self.epoch = split, int(size), int(seed), 0
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)

    def __len__(self):
        return len(self.split)

    def __getitem__(self, i):
        import torch

        from imaginenav_data.encoding import decode_png_rgb
        from imaginenav_train.where2imagine import flip_pair

        rgb, t = decode_png_rgb(self.split.images[int(i)]), self.split.targets[int(i)].astype(np.float64)
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        if rng.random() < 0.5:
            rgb, t = flip_pair(rgb, t)
        rgb = _prev_crop_resize(rgb, self.size, rng)
        rgb = _prev_colour_jitter(rgb, rng)
        z = ((t - self.mean) / self.std).astype(np.float32)
        return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))), torch.from_numpy(z)


def _prev_loader(ds, batch_size, sampler, workers):
    from torch.utils.data import DataLoader

    from imaginenav_train.where2imagine import _worker_init

    return DataLoader(ds, batch_size=batch_size, sampler=sampler, shuffle=False, num_workers=workers,
                      drop_last=True, worker_init_fn=_worker_init if workers else None,
                      persistent_workers=False, prefetch_factor=4 if workers else None)


# --------------------------------------------------------------------------------------- both paths


def _optimizer(model, fused: bool):
    import torch

    decay = [p for p in model.parameters() if p.ndim > 1]
    no_decay = [p for p in model.parameters() if p.ndim <= 1]
    return torch.optim.AdamW([{"params": decay, "weight_decay": 0.05}, {"params": no_decay, "weight_decay": 0.0}],
                             lr=1e-3, fused=True if fused else None)


class _Path:
    """One training path: an endless stream of batches, a model and its optimizer; ``step()`` times one step."""

    def __init__(self, current: bool, data, image_size: int, batch_size: int, workers: int, seed: int = 0):
        import torch

        from imaginenav_train.models import build_where2imagine, cpu_training_layout
        from imaginenav_train.where2imagine import PairTorchDataset, epoch_batches, iterate_batches

        self.current, self.workers = current, workers
        torch.manual_seed(seed)
        self.model = build_where2imagine({})
        if current:
            cpu_training_layout(self.model)
        self.model.train()
        self.opt = _optimizer(self.model, fused=current)
        n = len(data.train)
        if current:
            ds = PairTorchDataset(data.train, image_size, data.target_mean, data.target_std, augment=True, seed=seed)
        else:
            ds = _PreviousPairDataset(data.train, image_size, data.target_mean, data.target_std, seed=seed)

        def stream():
            epoch = 0
            while True:
                epoch += 1
                ds.epoch = epoch
                sampler = torch.utils.data.RandomSampler(range(n), generator=torch.Generator().manual_seed(epoch))
                if current:
                    yield from iterate_batches(ds, epoch_batches(sampler, batch_size), workers=workers)
                else:
                    yield from _prev_loader(ds, batch_size, sampler, workers)

        self.batches = stream()
        self.ds = ds

    def step(self) -> dict:
        import torch

        from imaginenav_train.where2imagine import _normalise

        t0 = time.perf_counter()
        x, z = next(self.batches)
        t1 = time.perf_counter()
        out = self.model(_normalise(x, self.current))
        loss = torch.nn.functional.mse_loss(out.float(), z)
        t2 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        self.opt.step()
        float(loss.detach())
        t4 = time.perf_counter()
        return {"data": t1 - t0, "forward": t2 - t1, "backward": t3 - t2, "optimizer": t4 - t3}


def _summary(rounds: list, batch_size: int) -> dict:
    """rounds: per round, a list of per-step phase dicts."""
    rates = [len(r) * batch_size / sum(sum(s.values()) for s in r) for r in rounds]
    steps = [s for r in rounds for s in r]
    ms = {k: 1000 * sum(s[k] for s in steps) / len(steps) for k in PHASES}
    ms["total"] = sum(ms[k] for k in PHASES)
    return {"samples_per_s": statistics.median(rates), "samples_per_s_rounds": rates, "step_ms": ms}


def in_memory_samples_per_s(image_size: int, batch_size: int, steps: int, warm: int = 2) -> float:
    """Where2Imagine training samples/s of the current CPU path (layout, fused AdamW) fed in-memory uint8
    tensors: the compute ceiling, and the quickstart's machine probe."""
    import torch

    from imaginenav_train.models import build_where2imagine, cpu_training_layout
    from imaginenav_train.where2imagine import _normalise

    torch.manual_seed(0)
    m = cpu_training_layout(build_where2imagine({}))
    m.train()
    opt = _optimizer(m, fused=True)
    x = torch.randint(0, 256, (batch_size, image_size, image_size, 3), dtype=torch.uint8).permute(0, 3, 1, 2)
    z = torch.randn(batch_size, 3)

    def step():
        loss = torch.nn.functional.mse_loss(m(_normalise(x, True)), z)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return _steps_per_s(step, steps, warm=warm) * batch_size


def _w2i_compare(data_path, image_size, batch_size, steps, rounds, workers, cache_mb, log) -> dict:
    import torch

    from imaginenav_train.where2imagine import PairTorchDataset, load_pair_data

    t = time.perf_counter()
    d_prev = load_pair_data(data_path)
    load_prev = time.perf_counter() - t
    t = time.perf_counter()
    d_cur = load_pair_data(data_path, cache_mb=cache_mb)
    load_cur = time.perf_counter() - t
    log(f"  loaded {len(d_cur.train)} train pairs: {load_prev:.1f} s checking them (previous), {load_cur:.1f} s "
        f"checking + decoding into the cache ({d_cur.train.cached} cached, --cache-mb {cache_mb:g})")
    paths = {"previous": _Path(False, d_prev, image_size, batch_size, workers),
             "current": _Path(True, d_cur, image_size, batch_size, workers)}
    for p in paths.values():
        for _ in range(2):  # warm-up: allocator, oneDNN primitives, worker start
            p.step()
    done = {k: [] for k in paths}
    names = list(paths)
    for r in range(rounds):
        for k in names:
            done[k].append([])
        for i in range(steps):  # step by step, in alternating order: both paths see the same load on a shared CPU
            for k in (names if i % 2 == 0 else names[::-1]):
                done[k][-1].append(paths[k].step())
        rates = {k: len(v[-1]) * batch_size / sum(sum(s.values()) for s in v[-1]) for k, v in done.items()}
        log(f"  round {r + 1}/{rounds}: " + ", ".join(f"{k} {v:.1f} samples/s" for k, v in rates.items()))
    res = {k: _summary(v, batch_size) for k, v in done.items()}
    res["speedup"] = res["current"]["samples_per_s"] / res["previous"]["samples_per_s"]
    del paths

    mem = in_memory_samples_per_s(image_size, batch_size, steps)  # the compute ceiling
    # the loaders alone, one process
    n = min(len(d_prev.train), 512)
    prev_ds = _PreviousPairDataset(d_prev.train, image_size, d_prev.target_mean, d_prev.target_std)
    t = time.perf_counter()
    for i in range(n):
        prev_ds[i]
    one = n / (time.perf_counter() - t)
    cur_ds = PairTorchDataset(d_cur.train, image_size, d_cur.target_mean, d_cur.target_std, augment=True)
    cur_ds.params()
    t = time.perf_counter()
    for lo in range(0, n - batch_size + 1, batch_size):
        cur_ds.batch(range(lo, lo + batch_size))
    batch_rate = (n // batch_size * batch_size) / (time.perf_counter() - t) if n >= batch_size else None
    multi = None
    if workers:
        sampler = torch.utils.data.RandomSampler(range(len(prev_ds)), generator=torch.Generator().manual_seed(0))
        it = iter(_prev_loader(prev_ds, batch_size, sampler, workers))
        next(it)  # worker start-up is not decoding
        k, t = 0, time.perf_counter()
        for xb, _ in it:
            k += len(xb)
            if k >= n:
                break
        multi = k / (time.perf_counter() - t)
    return {
        "pairs": len(d_cur.train), "stored_size": list(d_cur.train.size), "cache_mb": cache_mb,
        "cached_pairs": d_cur.train.cached, "load_seconds": {"previous": load_prev, "current": load_cur},
        "rounds": rounds, "steps_per_round": steps, **res,
        "train_samples_per_s_in_memory": mem, "loader_samples_per_s": res["current"]["samples_per_s"],
        "ratio_loader_to_in_memory": res["current"]["samples_per_s"] / mem,
        "decode_pairs_per_s_one_worker": one, "decode_pairs_per_s_all_workers": multi,
        "batch_pairs_per_s_one_process": batch_rate,
    }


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


def run_bench(*, data, image_size=64, batch_size=64, steps=10, rounds=3, workers=0, threads=2, cache_mb=2048,
              pointnav_data=None, checkpoint=None, log=print) -> dict:
    import torch

    from imaginenav_train.where2imagine import load_pair_data

    load_pair_data(data)  # fail early, before minutes of timing, on a bad --data
    torch.set_num_threads(threads)
    policy = os.environ.get("OMP_WAIT_POLICY", "unset (libgomp spins)")
    log(f"bench train: Where2Imagine ResNet-18 at {image_size}x{image_size}, batch {batch_size}, {threads} threads, "
        f"{workers} loader workers, OMP_WAIT_POLICY {policy}; {rounds} rounds of {steps} steps per path")
    w = _w2i_compare(data, image_size, batch_size, steps, rounds, workers, cache_mb, log)
    log(f"  previous {w['previous']['samples_per_s']:.1f}, current {w['current']['samples_per_s']:.1f} samples/s "
        f"({w['speedup']:.2f}x); in-memory {w['train_samples_per_s_in_memory']:.1f} samples/s")
    pano = _panorama_latency(image_size, checkpoint)
    log(f"  panorama (6 views, 1 core): {pano['median_ms']:.1f} ms")
    torch.set_num_threads(threads)
    pn = _pointnav(steps, pointnav_data, log)
    return {
        "where2imagine": {"image_size": image_size, "batch_size": batch_size, "threads": threads, "workers": workers,
                          "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), **w},
        "panorama_inference": pano,
        "pointnav": pn,
        "data": str(data),
    }


def _phases(ms: dict) -> str:
    return ", ".join(f"{k} {ms[k]:.0f}" for k in PHASES) + f" ms/step (total {ms['total']:.0f})"


def format_table(res: dict) -> str:
    w, p, n = res["where2imagine"], res["panorama_inference"], res["pointnav"] or {}
    prev, cur = w["previous"], w["current"]
    rows = [
        ("Where2Imagine train, previous path", f"{prev['samples_per_s']:.1f} samples/s  ({_phases(prev['step_ms'])})"),
        ("Where2Imagine train, current path", f"{cur['samples_per_s']:.1f} samples/s  ({_phases(cur['step_ms'])})"),
        ("  current / previous", f"{w['speedup']:.2f}x (medians of {w['rounds']} rounds of {w['steps_per_round']} "
                                 f"steps each, interleaved step by step)"),
        ("  current model, in-memory tensors", f"{w['train_samples_per_s_in_memory']:.1f} samples/s "
                                               f"(real path / in-memory {w['ratio_loader_to_in_memory']:.2f})"),
        ("  previous loader: decode + augment, one worker", f"{w['decode_pairs_per_s_one_worker']:.0f} pairs/s"),
    ]
    if w.get("decode_pairs_per_s_all_workers"):
        rows.append((f"  previous loader, {w['workers']} workers",
                     f"{w['decode_pairs_per_s_all_workers']:.0f} pairs/s"))
    if w.get("batch_pairs_per_s_one_process"):
        rows.append(("  current batches from the cache, one process",
                     f"{w['batch_pairs_per_s_one_process']:.0f} pairs/s"))
    rows.append(("  load: check (previous) / check + decode into the cache",
                 f"{w['load_seconds']['previous']:.1f} s / {w['load_seconds']['current']:.1f} s "
                 f"({w['cached_pairs']}/{w['pairs']} pairs cached)"))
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
    head = (f"bench train ({w['threads']} torch threads, {w['workers']} loader workers, OMP_WAIT_POLICY "
            f"{w.get('omp_wait_policy') or 'unset'}, ResNet-18 {w['image_size']}x{w['image_size']}, "
            f"batch {w['batch_size']}, data {res['data']})")
    return "\n".join([head] + [f"  {a.ljust(width)}  {b}" for a, b in rows])
