"""``imaginenav bench agent``: the agent's speed on one core (measured here, never asserted in tests).

* one planning cycle broken down per component: the 6-view panorama, the 6 Where2Imagine
  inferences (one batch) with the depth pull-back, the ``warp`` and the ``oracle`` NVS, one memory
  update (the Where2Imagine backbone embedding + ``global`` memory add), the ``offline`` planner;
  totals with ``warp`` and with ``oracle`` against the issue's goal (<= 100 ms, moonshot 50 ms);
* the memory update latency at step 50 vs 500 for ``incremental`` vs ``global``
  (:func:`imaginenav_eval.agent.memory_bench.bench_memory`) and the NVS figures
  (:func:`imaginenav_eval.agent.nvs_bench.bench_nvs`);
* agent steps per second over whole episodes (the full loop: detector, memory, cycles, controller).

Wall-clock and CPU (process) time are both reported: on a shared machine the wall time includes
waiting for the core, the CPU time is what the agent itself costs. Without ``--w2i`` a freshly
initialised ResNet-18 runs (the same computation as a trained one).
"""

from __future__ import annotations

import time

import numpy as np


def _timed(fn):
    t0, p0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - p0


def _predictor(w2i, size):
    import torch

    from imaginenav_train.inference import Where2ImaginePredictor

    if w2i:
        return Where2ImaginePredictor.from_checkpoint(w2i), f"checkpoint {w2i}"
    from imaginenav_train.models import build_where2imagine

    torch.manual_seed(0)
    return Where2ImaginePredictor(build_where2imagine({}), {"input_size": size}), "fresh ResNet-18 (no checkpoint)"


def bench_cycle(predictor, env, episodes, cycles: int) -> dict:
    """Per-component seconds (wall, cpu) of ``cycles`` planning cycles at episode starts."""
    from imaginenav_eval.agent.encoders import make_encoder
    from imaginenav_eval.agent.imagination import make_imagination
    from imaginenav_eval.agent.memory import make_memory
    from imaginenav_eval.agent.nvs import make_nvs
    from imaginenav_eval.agent.planners import make_planner
    from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors
    from imaginenav_eval.agent.types import Goal, odom_pose
    from imaginenav_eval.sim.objects import CATEGORY_INDEX

    imag = make_imagination("where2imagine", predictor=predictor)
    warp, oracle = make_nvs("warp"), make_nvs("oracle")
    encoder = make_encoder("w2i", predictor=predictor)
    memory = make_memory("global", encoder)
    planner = make_planner("offline")
    parts = ("panorama", "where2imagine", "nvs_warp", "nvs_oracle", "memory_update", "planner")
    wall = {k: [] for k in parts}
    cpu = {k: [] for k in parts}
    step = 0
    for k in range(cycles + 1):  # the first cycle warms up (allocations, torch's first call)
        ep = episodes[k % len(episodes)]
        obs = env.reset(ep)
        sensors, priv = SimSensors(env), SimPrivileged(env)
        intr = sensors.intrinsics
        pose = odom_pose(obs)
        goal = Goal(task="objectnav", category=ep.object_category, category_index=CATEGORY_INDEX[ep.object_category])
        step += 1
        pano, w0, c0 = _timed(sensors.panorama)
        opts, w1, c1 = _timed(lambda: imag.propose(pano, pose, intr))
        _, w2, c2 = _timed(lambda: warp.fill(opts, pano, pose, intr))
        warped = [(o.rgb, o.depth, o.semantic, o.instance) for o in opts]
        for o in opts:
            o.rgb = None
        _, w3, c3 = _timed(lambda: oracle.fill(opts, pano, pose, intr, privileged=priv))
        for o, (rgb, d, s, i) in zip(opts, warped):  # the planner sees the warped views (the default)
            o.rgb, o.depth, o.semantic, o.instance = rgb, d, s, i
        _, w4, c4 = _timed(lambda: memory.add(obs["rgb"], pose, step))
        _, w5, c5 = _timed(lambda: planner.choose(opts, memory.keyframes(), goal, step=step, embed=encoder.embed))
        if k == 0:
            continue
        for name, w, c in zip(parts, (w0, w1, w2, w3, w4, w5), (c0, c1, c2, c3, c4, c5)):
            wall[name].append(w)
            cpu[name].append(c)
    res = {}
    for name in parts:
        res[f"{name}_ms"] = float(np.median(wall[name]) * 1e3)
        res[f"{name}_cpu_ms"] = float(np.median(cpu[name]) * 1e3)
    for nvs in ("warp", "oracle"):
        for suffix in ("_ms", "_cpu_ms"):
            res[f"cycle_{nvs}{suffix}"] = sum(res[f"{p}{suffix}"] for p in
                                              ("panorama", "where2imagine", f"nvs_{nvs}", "memory_update", "planner"))
    res["cycles_timed"] = cycles
    return res


def bench_episodes(predictor, env, episodes, n: int, nvs: str = "warp", progress: bool = False) -> dict:
    """Agent steps per second over ``n`` whole episodes of the full agent (``env``'s step limit)."""
    from tqdm import tqdm

    from imaginenav_eval.agent.agent import build_imaginenav
    from imaginenav_eval.agent.sim_bridge import episode_inputs
    from imaginenav_eval.agent.types import AgentOptions

    # a fresh (untrained) Where2Imagine puts every waypoint next to the agent, which would only
    # turn on the spot: without a checkpoint the episodes use the uniform 2 m imagination instead
    trained = bool(getattr(predictor, "_bench_trained", False))
    spec = AgentOptions(imagination="where2imagine" if trained else "uniform", nvs=nvs, memory="global",
                     memory_encoder="w2i", planner="offline", controller="geometric")
    agent = build_imaginenav(spec, predictor=predictor)
    steps = cycles = 0
    wall = cpu = 0.0
    bar = tqdm(total=n * env.config.max_steps, desc="agent steps", disable=not progress, leave=False)
    for ep in episodes[:n]:
        obs = env.reset(ep)
        inputs = episode_inputs(env, agent, ep, obs)  # what the runner gives it
        agent.reset(inputs.goal, inputs.sensors, inputs.handle)
        obs = inputs.observe(obs)
        done = False
        t0, p0 = time.perf_counter(), time.process_time()
        while not done:
            obs, _, done, _ = env.step(agent.act(obs))
            obs = inputs.observe(obs)
            bar.update(1)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - p0
        steps += env.steps
        cycles += agent.episode_info()["planning_cycles"]
    bar.close()
    return {"episode_imagination": spec.imagination, f"episode_steps_per_s_{nvs}": steps / wall,
            f"episode_steps_per_cpu_s_{nvs}": steps / cpu, f"episode_steps_{nvs}": steps,
            f"episode_cycles_{nvs}": cycles}


def run_agent_bench(size: int = 128, cycles: int = 20, episodes: int = 1, episode_steps: int = 200, seed: int = 0,
                    w2i=None, core: int | None = None, memory: bool = True, nvs: bool = True,
                    progress: bool = False) -> dict:
    import os

    from tqdm import tqdm

    from imaginenav_eval.sim.bench import one_core
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    out: dict = {}
    stages = ["cycle", "episodes"] + (["memory"] if memory else []) + (["nvs"] if nvs else [])
    bar = tqdm(stages, desc="bench agent", disable=not progress)
    with one_core(core) as used:
        predictor, source = _predictor(w2i, size)
        predictor._bench_trained = bool(w2i)
        house = generate_house(seed)
        eps = generate_episodes(house, max(cycles, episodes, 1), seed=seed + 1, task="objectnav")
        env = NavEnv(width=size, height=size, max_steps=episode_steps)
        env.load_house(house)
        for stage in bar:
            bar.set_postfix_str(stage)
            if stage == "cycle":
                out.update(bench_cycle(predictor, env, eps, cycles))
            elif stage == "episodes":
                out.update(bench_episodes(predictor, env, eps, episodes, "warp", progress=progress))
            elif stage == "memory":
                from imaginenav_eval.agent.memory_bench import bench_memory

                m = bench_memory(steps=(50, 500), pin=False, kinds=("incremental", "global"))
                for kind, r in m["kinds"].items():
                    out[f"memory_{kind}_step50_ms"] = r["latency_ms"][50]
                    out[f"memory_{kind}_step500_ms"] = r["latency_ms"][500]
                    out[f"memory_{kind}_ratio_500_50"] = r["ratio"]
        env.close()
    if "nvs" in stages:  # pins itself to the same core
        from imaginenav_eval.agent.nvs_bench import bench_nvs

        n = bench_nvs(seeds=(seed,), cycles=max(4, cycles // 2), width=size, height=size, core=used)
        for k in ("warp_ms_per_option", "oracle_ms_per_option", "warp_hole_fraction_mean"):
            if k in n:
                out[f"nvs_{k}"] = n[k]
    out.update({
        "cycle_goal_ms": 100.0,
        "cycle_moonshot_ms": 50.0,
        "cycle_warp_meets_goal": out["cycle_warp_cpu_ms"] <= 100.0,
        "cycle_oracle_meets_goal": out["cycle_oracle_cpu_ms"] <= 100.0,
        "where2imagine": source,
        "episode_step_limit": episode_steps,
        "resolution": f"{size}x{size}",
        "threads": 1,
        "core": used,
        "scene_id": house.scene_id,
        "agent": f"{out.get('episode_imagination')} imagination + warp + global memory (w2i encoder) + offline planner "
                 "+ geometric controller",
    })
    return out
