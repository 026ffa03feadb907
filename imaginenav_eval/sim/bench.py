"""``imaginenav bench sim``: measured simulator speed on one core (never asserted in tests)."""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np


@contextlib.contextmanager
def one_core(core: int | None = None):
    """Run the block on one CPU core (yields the core); the caller's affinity comes back after."""
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        yield pin_to_one_core(core)
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)


def pin_to_one_core(core: int | None = None) -> int:
    """Restrict this process to one CPU core; returns the core used."""
    os.environ.setdefault("LP_NUM_THREADS", "0")
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    c = allowed[0] if core is None else core
    if c not in allowed:
        from imaginenav_data.errors import UserError

        raise UserError(f"--core {c}: not available (allowed: {allowed})")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {c})
    return c


def time_house_generation(seeds, preset: str = "standard") -> dict:
    """Seconds per house for generation + navigation grid + every goal category's distance field
    (``house_s_mean`` / ``house_s_max``: the same work as before renderer reuse, so comparable)."""
    from imaginenav_eval.sim.episodes import objects_distance_field
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES

    times = []
    for s in seeds:
        t0 = time.perf_counter()
        h = generate_house(s, preset)
        _ = h.navgrid
        for c in GOAL_CATEGORIES:
            ids = [o.id for o in h.objects_of(c)]
            if ids:
                objects_distance_field(h, ids)
        times.append(time.perf_counter() - t0)
    return {"house_s_mean": float(np.mean(times)), "house_s_max": float(np.max(times))}


def time_house_render_setup(seeds, size: int, preset: str = "standard") -> dict:
    """Seconds per house for its rendering set-up: the mesh, a :class:`Renderer`, its first frame
    (GL upload, the draw list of the camera's floor cell) and ``close``, all houses in this
    process's GL context after a warm-up house, as a collect-demos worker meets new houses
    (``house_render_s_mean`` / ``_max``). Generating the house is not included (``house_s_mean``)."""
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.renderer import Renderer

    times = []
    for k, s in enumerate(list(seeds)[:1] + list(seeds)):  # the first house twice: a warm-up
        h = generate_house(s, preset)
        x, y = h.navgrid.sample_navigable(np.random.default_rng(s), 1)[0]
        t0 = time.perf_counter()
        with Renderer(h.mesh, width=size, height=size) as r:
            r.render(x, y, 0.0)
        if k:
            times.append(time.perf_counter() - t0)
    return {"house_render_s_mean": float(np.mean(times)), "house_render_s_max": float(np.max(times))}


class _Stepper:
    """Agent steps through ``NavEnv.step`` (80 % shortest-path actions, 20 % random moves and turns),
    timed in chunks so that two configurations can be interleaved on a busy machine."""

    def __init__(self, house, eps, render: bool, size: int, noise=None):
        from imaginenav_eval.sim.env import NavEnv
        from imaginenav_eval.sim.noise import NoiseOptions

        self.house, self.eps = house, eps
        self.env = NavEnv(render=render, width=size, height=size, noise=noise or NoiseOptions())
        self.env.load_house(house)
        self.env.reset(eps[0])  # warm-up: renderer creation, fields
        self.rng = np.random.default_rng(0)
        self.k, self.steps, self.t = 0, 0, 0.0
        self.done = True
        self.follower = None

    def run(self, n: int) -> None:
        from imaginenav_eval.sim.shortest_path import ShortestPathFollower

        env, left = self.env, n
        while left > 0:
            if self.done:
                env.reset(self.eps[self.k % len(self.eps)])
                self.k += 1
                self.follower = ShortestPathFollower(self.house.navgrid, env.goal_field)
                self.done = False
            a = self.follower.next_action(env.pose) if self.rng.random() < 0.8 else int(self.rng.integers(1, 4))
            t0 = time.perf_counter()
            _, _, self.done, _ = env.step(a)
            self.t += time.perf_counter() - t0
            self.steps += 1
            left -= 1

    def close(self) -> None:
        self.env.close()


def time_steps(seed: int, n_steps: int, size: int, noise=None, preset: str = "standard") -> dict:
    """Agent steps per second through ``NavEnv.step`` with RGB+depth+semantic rendering (and without).
    ``noise`` (a :class:`~imaginenav_eval.sim.noise.NoiseOptions` other than none): also with that noise,
    in chunks interleaved with the noise-free steps (same machine load), and their ratio."""
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    house = generate_house(seed, preset)
    eps = generate_episodes(house, 20, seed=5, task="objectnav")
    out = {}
    runs = {"steps_per_s": _Stepper(house, eps, True, size)}
    if noise is not None and not noise.is_none:
        runs["steps_per_s_noise"] = _Stepper(house, eps, True, size, noise)
    chunk = 50
    while any(r.steps < n_steps for r in runs.values()):
        for r in runs.values():
            r.run(min(chunk, n_steps - r.steps))
    for name, r in runs.items():
        out[name] = r.steps / r.t
        r.close()
    if "steps_per_s_noise" in out:
        out["noise_speed_ratio"] = out["steps_per_s_noise"] / out["steps_per_s"]
    r = _Stepper(house, eps, False, size)
    r.run(n_steps)
    out["steps_per_s_no_render"] = r.steps / r.t
    r.close()
    return out


def run_sim_bench(frames=3000, panoramas=500, steps=3000, houses=20, size=128, seed=0, core=None,
                  preset: str = "standard", noise=None) -> dict:
    with one_core(core) as core_used:
        return _run_sim_bench(frames, panoramas, steps, houses, size, seed, core_used, preset, noise)


def _run_sim_bench(frames, panoramas, steps, houses, size, seed, core_used, preset="standard", noise=None) -> dict:
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.render_bench import measure_render

    house = generate_house(seed, preset)
    r = measure_render(house.mesh, width=size, height=size, n_frames=frames, n_panoramas=panoramas, seed=seed)
    res = {
        "frames_per_s": float(r["frames_per_s"]),
        "panoramas_per_s": float(r["panoramas_per_s"]),
    }
    res.update(time_steps(seed, steps, size, noise, preset))
    res.update(time_house_generation(range(seed, seed + houses), preset))
    res.update(time_house_render_setup(range(seed, seed + houses), size, preset))
    res["house_setup_s_mean"] = res["house_s_mean"] + res["house_render_s_mean"]
    res.update({
        "resolution": f"{size}x{size}",
        "outputs": "rgb+depth+semantic",
        "noise": "none" if noise is None else noise.label(),
        "threads": 1,
        "core": core_used,
        "device": r.get("device", ""),
        "triangles": house.mesh.num_triangles,
        "scene_id": house.scene_id,
    })
    return res
