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


def time_steps(seed: int, n_steps: int, size: int, preset: str = "standard") -> dict:
    """Agent steps per second through ``NavEnv.step`` with RGB+depth+semantic rendering."""
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.shortest_path import ShortestPathFollower

    house = generate_house(seed, preset)
    eps = generate_episodes(house, 20, seed=5, task="objectnav")
    rng = np.random.default_rng(0)
    out = {}
    for render in (True, False):
        env = NavEnv(render=render, width=size, height=size)
        env.load_house(house)
        env.reset(eps[0])  # warm-up: renderer creation, fields
        done_steps, k, t_total = 0, 0, 0.0
        while done_steps < n_steps:
            env.reset(eps[k % len(eps)])
            k += 1
            follower = ShortestPathFollower(house.navgrid, env.goal_field)
            done = False
            while not done and done_steps < n_steps:
                a = follower.next_action(env.pose) if rng.random() < 0.8 else int(rng.integers(1, 4))
                t0 = time.perf_counter()
                _, _, done, _ = env.step(a)
                t_total += time.perf_counter() - t0
                done_steps += 1
        env.close()
        out["steps_per_s" if render else "steps_per_s_no_render"] = done_steps / t_total
    return out


def run_sim_bench(frames=3000, panoramas=500, steps=3000, houses=20, size=128, seed=0, core=None,
                  preset: str = "standard") -> dict:
    with one_core(core) as core_used:
        return _run_sim_bench(frames, panoramas, steps, houses, size, seed, core_used, preset)


def _run_sim_bench(frames, panoramas, steps, houses, size, seed, core_used, preset="standard") -> dict:
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.render_bench import measure_render

    house = generate_house(seed, preset)
    r = measure_render(house.mesh, width=size, height=size, n_frames=frames, n_panoramas=panoramas, seed=seed)
    res = {
        "frames_per_s": float(r["frames_per_s"]),
        "panoramas_per_s": float(r["panoramas_per_s"]),
    }
    res.update(time_steps(seed, steps, size, preset))
    res.update(time_house_generation(range(seed, seed + houses), preset))
    res.update(time_house_render_setup(range(seed, seed + houses), size, preset))
    res["house_setup_s_mean"] = res["house_s_mean"] + res["house_render_s_mean"]
    res.update({
        "resolution": f"{size}x{size}",
        "outputs": "rgb+depth+semantic",
        "threads": 1,
        "core": core_used,
        "device": r.get("device", ""),
        "triangles": house.mesh.num_triangles,
        "scene_id": house.scene_id,
    })
    return res
