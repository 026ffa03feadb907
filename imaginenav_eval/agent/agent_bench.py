"""``imaginenav bench agent``: the agent's speed on one core (measured here, never asserted in tests).

* one planning cycle of the agent as ``imaginenav eval`` builds it (its per-image feature cache and
  batched embedding included), at episode starts, broken down per component by the agent's own
  timers: the memory taking in the frame, the detector, the 6-view panorama, the 6 Where2Imagine
  inferences (one batch) with the depth pull-back, the ``warp`` or the ``oracle`` NVS, the
  ``offline`` planner (with the batched embedding of the memory's frames and of the imagined
  views), the controller's first action; totals with ``warp`` and with ``oracle`` against the
  issue's goal (<= 100 ms, moonshot 50 ms);
* the memory update latency at step 50 vs 500 for ``incremental`` vs ``global``
  (:func:`imaginenav_eval.agent.memory_bench.bench_memory`) and the NVS figures
  (:func:`imaginenav_eval.agent.nvs_bench.bench_nvs`);
* agent steps per second over whole episodes (the full loop: detector, memory, cycles, controller)
  and the mean planning cycle there (mid-episode cycles also embed the frames since the last one);
* with a perception checkpoint (``--perception``): the same episodes with the learned perception
  (``--detector learned --planner-semantics learned``) and the segmenter's cost, from its own
  counters (:class:`imaginenav_eval.agent.perception.Perception`): CPU ms per step (the current
  frame, one pass) and per planning cycle (the offered imagined views, one batched pass), the views
  per batch, and its share of the agent's CPU time.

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


CYCLE_PARTS = ("memory", "detector", "panorama", "imagination", "nvs", "planner")


def bench_cycle(predictor, env, episodes, cycles: int, nvs_kinds=("warp", "oracle"), offer_all=None) -> dict:
    """Milliseconds of the agent's own planning cycle (wall and CPU) at ``cycles`` episode starts, per NVS
    kind: the full agent (Where2Imagine imagination, global memory with the Where2Imagine encoder, offline
    planner, geometric controller) exactly as ``imaginenav eval`` builds it, its feature cache included,
    timed around its first step — the memory taking in the frame, the detector, the panorama, the six
    Where2Imagine waypoints with the pull-back, the NVS, the planner (the memory's batched embedding and the
    imagined views' embeddings for novelty are in its share) and the controller's first action. Per
    component: the agent's own timers (CPU time); ``cycle_<nvs>_ms`` / ``cycle_<nvs>_cpu_ms``: the whole step
    (wall / CPU). ``offer_all`` (default: when the predictor is not marked ``_bench_trained``): every waypoint
    goes to the planner, as a fresh ResNet-18 pulls them all back next to the agent."""
    from imaginenav_eval.agent.agent import build_imaginenav
    from imaginenav_eval.agent.sim_bridge import episode_inputs
    from imaginenav_eval.agent.types import AgentOptions

    res: dict = {}
    for nvs in nvs_kinds:
        spec = AgentOptions(imagination="where2imagine", nvs=nvs, memory="global", memory_encoder="w2i",
                            planner="offline", controller="geometric")
        agent = build_imaginenav(spec, predictor=predictor, timing=True)
        agent.clock = time.process_time  # CPU time per component (a busy machine's wall time waits for the core)
        if offer_all if offer_all is not None else not getattr(predictor, "_bench_trained", True):
            # a fresh ResNet-18 pulls every waypoint back next to the agent, which the agent does not offer
            # the planner: offer them all (the same computation as a trained model's waypoints)
            agent.min_option_distance = 0.0
        parts: dict[str, list[float]] = {k: [] for k in CYCLE_PARTS + ("controller",)}
        wall: list[float] = []
        cpu: list[float] = []
        k = 0
        while len(wall) < cycles + 1 and k < 4 * (cycles + 1):  # the first cycle warms up
            ep = episodes[k % len(episodes)]
            k += 1
            obs = env.reset(ep)
            inputs = episode_inputs(env, agent, ep, obs)  # what the runner gives it
            agent.seed(k)
            agent.reset(inputs.goal, inputs.sensors, inputs.handle)
            agent.times.clear()
            _, w, c = _timed(lambda: agent.act(inputs.observe(obs)))
            if not agent.times.get("planner"):  # the goal was in sight: no planning cycle at this start
                continue
            wall.append(w)
            cpu.append(c)
            t = {name: float(sum(v)) for name, v in agent.times.items()}
            for name in CYCLE_PARTS:
                parts[name].append(t.get(name, 0.0))
            # the agent's controller timer runs from before the cycle to the action: the cycle's parts out
            parts["controller"].append(max(0.0, t.get("controller", 0.0) - sum(t.get(p, 0.0) for p in CYCLE_PARTS[2:])))
        if len(wall) < 2:
            raise RuntimeError("bench agent: no planning cycle at these episode starts (the goal was always in sight)")
        for name, v in parts.items():
            key = {"imagination": "where2imagine", "nvs": f"nvs_{nvs}", "memory": "memory_update"}.get(name, name)
            if key in res and name != "nvs":  # the components outside the NVS: the first kind's figures
                continue
            res[f"{key}_ms"] = float(np.median(v[1:]) * 1e3)
        res[f"cycle_{nvs}_ms"] = float(np.median(wall[1:]) * 1e3)
        res[f"cycle_{nvs}_cpu_ms"] = float(np.median(cpu[1:]) * 1e3)
    res["cycles_timed"] = cycles
    cache = getattr(predictor, "cache_hits", None)
    if cache is not None:
        res["feature_cache_hits"] = int(predictor.cache_hits)
        res["feature_cache_misses"] = int(predictor.cache_misses)
    return res


def cycle_figures(w2i=None, size: int = 128, cycles: int = 10, seed: int = 0, nvs_kinds=("oracle",)) -> dict:
    """:func:`bench_cycle` on its own (one torch thread, house ``seed``'s episode starts): the planning-cycle
    figures ``imaginenav bench eval`` reports beside its episodes per minute."""
    import torch

    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        predictor, source = _predictor(w2i, 64)
        predictor._bench_trained = bool(w2i)
        house = generate_house(seed)
        eps = generate_episodes(house, max(cycles, 1), seed=seed + 1, task="objectnav")
        env = NavEnv(width=size, height=size)
        env.load_house(house)
        try:
            res = bench_cycle(predictor, env, eps, cycles, nvs_kinds=nvs_kinds)
        finally:
            env.close()
    finally:
        torch.set_num_threads(threads)
    res["where2imagine"] = source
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
    agent = build_imaginenav(spec, predictor=predictor, timing=True)
    agent.clock = time.process_time
    agent.times.clear()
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
    in_cycles = sum(float(sum(agent.times.get(k, []))) for k in ("panorama", "imagination", "nvs", "planner"))
    return {"episode_imagination": spec.imagination, f"episode_steps_per_s_{nvs}": steps / wall,
            f"episode_steps_per_cpu_s_{nvs}": steps / cpu, f"episode_steps_{nvs}": steps,
            f"episode_cycles_{nvs}": cycles,
            # CPU ms per cycle; mid-episode cycles embed the frames since the last cycle too (the planner's share)
            f"episode_cycle_cpu_ms_{nvs}": 1e3 * in_cycles / max(cycles, 1)}


def bench_perception(predictor, env, episodes, n: int, perception, progress: bool = False) -> dict:
    """The segmenter's cost in ``n`` whole episodes of the agent with learned perception (the learned detector
    and the offline planner's learned semantics; otherwise :func:`bench_episodes`' agent)."""
    from tqdm import tqdm

    from imaginenav_eval.agent.agent import build_imaginenav
    from imaginenav_eval.agent.sim_bridge import episode_inputs
    from imaginenav_eval.agent.types import AgentOptions

    trained = bool(getattr(predictor, "_bench_trained", False))
    spec = AgentOptions(imagination="where2imagine" if trained else "uniform", nvs="warp", memory="global",
                        memory_encoder="w2i", planner="offline", controller="geometric", detector="learned",
                        planner_semantics="learned")
    agent = build_imaginenav(spec, predictor=predictor, segmenter=perception)
    tot: dict = {}
    steps = 0
    cpu = 0.0
    bar = tqdm(total=n * env.config.max_steps, desc="agent steps (learned perception)", disable=not progress,
               leave=False)
    for ep in episodes[:n]:
        obs = env.reset(ep)
        inputs = episode_inputs(env, agent, ep, obs)
        if inputs.privileged:
            raise RuntimeError(f"bench agent: the learned-perception agent was granted {inputs.privileged}")
        agent.reset(inputs.goal, inputs.sensors, inputs.handle)
        obs = inputs.observe(obs)
        done = False
        p0 = time.process_time()
        while not done:
            obs, _, done, _ = env.step(agent.act(obs))
            obs = inputs.observe(obs)
            bar.update(1)
        cpu += time.process_time() - p0
        steps += env.steps
        for k, v in agent.perception.stats().items():
            tot[k] = tot.get(k, 0) + v
    bar.close()

    def per(k, calls):
        return 1e3 * tot[k] / tot[calls] if tot.get(calls) else float("nan")

    seg_cpu = tot.get("step_cpu_s", 0.0) + tot.get("cycle_cpu_s", 0.0)
    return {"perception_steps": steps, "perception_cycles": int(tot.get("cycle_calls", 0)),
            "perception_step_cpu_ms": per("step_cpu_s", "step_calls"),
            "perception_step_ms": per("step_wall_s", "step_calls"),
            "perception_cycle_cpu_ms": per("cycle_cpu_s", "cycle_calls"),
            "perception_cycle_ms": per("cycle_wall_s", "cycle_calls"),
            "perception_views_per_cycle": tot["cycle_images"] / tot["cycle_calls"] if tot.get("cycle_calls")
            else float("nan"),
            "perception_share_of_agent_cpu": seg_cpu / cpu if cpu > 0 else float("nan"),
            "episode_steps_per_cpu_s_learned_perception": steps / cpu if cpu > 0 else float("nan"),
            "perception_input_size": int(getattr(perception.runner, "input_size", 0) or 0)}


def run_agent_bench(size: int = 128, cycles: int = 20, episodes: int = 1, episode_steps: int = 200, seed: int = 0,
                    w2i=None, core: int | None = None, memory: bool = True, nvs: bool = True,
                    progress: bool = False, perception=None) -> dict:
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
    stages = (["cycle", "episodes"] + (["perception"] if perception else []) + (["memory"] if memory else [])
              + (["nvs"] if nvs else []))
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
            elif stage == "perception":
                from imaginenav_eval.agent.perception import Perception

                out.update(bench_perception(predictor, env, eps, episodes, Perception.from_checkpoint(perception),
                                            progress=progress))
                out["perception"] = f"checkpoint {perception}"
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
