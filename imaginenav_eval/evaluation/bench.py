"""``imaginenav bench eval``: episodes per minute of whole evaluations."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imaginenav_eval.evaluation.run_config import RunOptions, validate_spec
from imaginenav_eval.evaluation.run_folder import read_results
from imaginenav_eval.evaluation.runner import run_eval
from imaginenav_eval.evaluation.selection import limit_indices, select_episodes


def bench_eval(*, episodes: int = 20, task: str = "all", workers: int = 2, w2i=None, pointnav=None,
               controllers=("learned", "geometric"),
               size: int = 128, max_steps: int = 500, vlm_latency_s: float = 2.0, progress: bool = False,
               keep: str | None = None, baseline: str | None = None, baseline_w2i=None, repeats: int = 1,
               cycles: int = 10,
               noise=None, perception=None, perception_rule=None) -> dict:
    """Episodes per minute of whole evaluations (worker start-up included) on ``--limit episodes`` of
    grid-val (``task``: objectnav, insinav or all), for the offline planner + oracle NVS with each controller;
    and what 1,000 episodes cost
    here and with a remote VLM (planner calls per episode × ``vlm_latency_s``).

    Wall-clock figures depend on what else runs on the machine, so each row also gives the CPU seconds
    per episode (the episode's thread; the renderer runs in it) and the episodes/minute that means on
    ``workers`` idle cores (``60 · workers / cpu_s``).

    ``baseline``: a checkout of other code (the previous release, say): each row is also run by that
    code's own ``imaginenav bench eval`` (a subprocess on its PYTHONPATH), interleaved with this code's
    (baseline, this, baseline, this ... ``repeats`` times each); the row gives both medians, their ratio
    and whether the two gave the same results (success rate, steps and planning cycles per episode).
    ``baseline_w2i``: the Where2Imagine checkpoint that code runs (None: ``w2i``; an older checkout cannot
    read an int8 copy, so it runs the float32 run, and the results then need not be the same).
    ``cycles`` > 0: the planning cycle's milliseconds (:func:`imaginenav_eval.agent.agent_bench.cycle_figures`,
    oracle NVS, this code) are reported too. ``noise``: the simulator's
    :class:`~imaginenav_eval.sim.noise.NoiseOptions` (None: none). ``perception``: a segmenter checkpoint; the rows
    then run the learned perception (``--perception-preset learned``: the learned detector on ObjectNav, SIFT on
    InsINav, the planner's semantics from the segmenter) with ``perception_rule`` (``--perception-rule``)."""
    base_w2i = baseline_w2i or w2i
    eps, source = select_episodes(split="grid-val", task=task)
    indices = limit_indices(len(eps), episodes)
    rows = []
    for ctrl in controllers:
        if ctrl == "learned" and not pointnav:
            rows.append({"config": f"offline planner + oracle NVS + {ctrl} controller",
                         "skipped": "no --pointnav checkpoint given"})
            continue
        runs, base_runs = [], []
        for rep in range(max(1, int(repeats))):
            if baseline:
                base_runs.append(_baseline_row(baseline, ctrl, episodes=episodes, task=task, workers=workers,
                                               w2i=base_w2i,
                                               pointnav=pointnav, size=size, perception=perception,
                                               perception_rule=perception_rule))
            runs.append(_row(eps, indices, source, ctrl, workers=workers, w2i=w2i, pointnav=pointnav, size=size,
                             max_steps=max_steps, vlm_latency_s=vlm_latency_s, progress=progress,
                             keep=keep if rep == 0 else None, noise=noise, perception=perception,
                             perception_rule=perception_rule))
        row = dict(runs[0])
        if len(runs) > 1:
            row["episodes_per_minute_runs"] = [r["episodes_per_minute"] for r in runs]
            row["episodes_per_minute"] = round(float(np.median(row["episodes_per_minute_runs"])), 2)
            row["cpu_ms_per_step"] = round(float(np.median([r["cpu_ms_per_step"] for r in runs])), 2)
        if baseline:
            old = [r["episodes_per_minute"] for r in base_runs]
            row["baseline"] = str(baseline)
            row["baseline_w2i"] = str(base_w2i) if base_w2i else None
            row["baseline_episodes_per_minute_runs"] = old
            row["baseline_episodes_per_minute"] = round(float(np.median(old)), 2)
            row["baseline_cpu_ms_per_step"] = round(float(np.median([r["cpu_ms_per_step"] for r in base_runs])), 2)
            row["speedup"] = round(row["episodes_per_minute"] / row["baseline_episodes_per_minute"], 3) \
                if row["baseline_episodes_per_minute"] > 0 else None
            same = ("success_rate", "steps_per_episode", "planning_cycles_per_episode")
            row["same_results_as_baseline"] = all(b.get(k) == r.get(k) for b in base_runs for r in runs for k in same)
        rows.append(row)
    from collections import Counter

    by_task = Counter(eps[i].task for i in indices)  # what the spread subset holds (not the split's mix)
    out = {"benchmark": "eval", "split": "grid-val", "task": task, "episodes": len(indices),
           "episodes_by_task": dict(sorted(by_task.items())), "size": size, "rows": rows,
           "repeats": max(1, int(repeats)), "noise": "none" if noise is None else noise.label(),
           "perception": str(perception) if perception else "truth (privileged)",
           "note": ("VLM estimate: planner calls/episode x the stated latency per call, one call at a time, "
                    "plus the local cost; --concurrency K divides the VLM part by about K")}
    if cycles > 0:
        from imaginenav_eval.agent.agent_bench import cycle_figures

        out["planning_cycle"] = cycle_figures(w2i=str(w2i) if w2i else None, size=size, cycles=cycles)
    return out


def _baseline_row(baseline, ctrl: str, *, episodes: int, workers: int, w2i, pointnav, size: int,
                  task: str = "all", perception=None, perception_rule=None) -> dict:
    """One row of ``imaginenav bench eval`` run by the code checked out at ``baseline``."""
    import json
    import os
    import subprocess
    import sys

    from imaginenav_data.errors import UserError

    root = Path(baseline).resolve()
    if not (root / "imaginenav_eval" / "evaluation" / "bench.py").is_file():
        raise UserError(f"--baseline {baseline}: not a checkout of this toolkit "
                        "(no imaginenav_eval/evaluation/bench.py)")
    argv = ["bench", "eval", "--json", "-n", str(episodes), "-j", str(workers), "--controller", ctrl,
            "--size", str(size), "--no-progress", *(["--task", task] if task != "all" else [])]
    if w2i:
        argv += ["--w2i", str(Path(w2i).resolve())]
    if pointnav:
        argv += ["--pointnav", str(Path(pointnav).resolve())]
    if perception:  # an older checkout without the option says so in its error
        argv += ["--perception", str(Path(perception).resolve())]
        if perception_rule:
            rule = Path(perception_rule)
            argv += ["--perception-rule", str(rule.resolve()) if rule.is_file() else str(perception_rule)]
    code = "import sys; from imaginenav_eval.cli.app import main; sys.argv[0] = 'imaginenav'; main()"
    env = {**os.environ, "PYTHONPATH": str(root)}
    p = subprocess.run([sys.executable, "-c", code, *argv], cwd=root, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise UserError(f"--baseline {baseline}: its bench eval failed ({(p.stderr or p.stdout).strip()[-300:]})")
    try:
        res = json.loads(p.stdout[p.stdout.index("{"):])
        return next(r for r in res["rows"] if "skipped" not in r)
    except (ValueError, KeyError, StopIteration):
        raise UserError(f"--baseline {baseline}: its bench eval printed no result row") from None


def _row(eps, indices, source, ctrl: str, *, workers: int, w2i, pointnav, size: int, max_steps: int,
         vlm_latency_s: float, progress: bool, keep: str | None, noise=None, perception=None,
         perception_rule=None) -> dict:
    """One controller's row: a whole evaluation of ``indices`` in a temporary run folder."""
    import shutil
    import tempfile

    from imaginenav_eval.agent.types import AgentOptions

    spec = AgentOptions(imagination="where2imagine" if w2i else "uniform", nvs="oracle", planner="offline",
                     controller=ctrl, memory="global", memory_encoder="w2i" if w2i else "stats",
                     w2i=str(w2i) if w2i else None, pointnav=str(pointnav) if pointnav else None)
    if perception:
        import dataclasses

        from imaginenav_eval.agent.perception import rule_option

        spec = dataclasses.replace(spec, detector="learned", planner_semantics="learned", perception=str(perception),
                                   perception_rule=rule_option(perception_rule))
    validate_spec(spec)
    from imaginenav_eval.evaluation.run_config import check_noise_for_spec

    check_noise_for_spec(noise, spec)
    cfg = RunOptions(spec=spec.to_json(), source=source, size=size, max_steps=max_steps,
                     noise=None if noise is None or noise.is_none else noise.to_json())
    tmp = Path(tempfile.mkdtemp(prefix="imaginenav-bench-eval-"))
    try:
        res = run_eval(tmp / "run", cfg, eps, indices, workers=workers, progress=progress, maps=0)
        recs = list(read_results(tmp / "run").values())
        if keep:
            shutil.copytree(tmp / "run", Path(keep) / ctrl, dirs_exist_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = len(recs)
    epm = 60.0 * n / res.wall_s if res.wall_s > 0 else float("nan")
    calls = float(np.mean([r["planning_cycles"] or 0 for r in recs])) if recs else 0.0
    steps = float(np.mean([r["steps"] for r in recs])) if recs else 0.0
    cpu = float(np.mean([r.get("cpu_s", 0.0) for r in recs])) if recs else float("nan")
    idle_epm = 60.0 * workers / cpu if cpu > 0 else float("nan")
    local_min = 1000.0 / epm if epm > 0 else float("nan")
    vlm_min = 1000.0 * calls * vlm_latency_s / 60.0
    return {
        "config": f"{spec.imagination} imagination + offline planner + oracle NVS + {ctrl} controller"
                  + (" + learned perception" if perception else ""),
        "episodes": n, "workers": workers, "wall_s": round(res.wall_s, 2),
        "episodes_per_minute": round(epm, 2), "steps_per_episode": round(steps, 1),
        "cpu_s_per_episode": round(cpu, 2), "cpu_ms_per_step": round(1000 * cpu / max(steps, 1), 2),
        "episodes_per_minute_idle_cores": round(idle_epm, 2),
        "planning_cycles_per_episode": round(calls, 2),
        "success_rate": round(float(np.mean([r["success"] for r in recs])), 3) if recs else None,
        "errors": res.errors,
        "minutes_per_1000_episodes_here": round(local_min, 1),
        "vlm_minutes_per_1000_episodes_serial": round(vlm_min + local_min, 1),
        "vlm_assumed_latency_s": vlm_latency_s,
    }
