"""``imaginenav bench eval``: episodes per minute of whole evaluations."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imaginenav_eval.evaluation.run_config import RunOptions, validate_spec
from imaginenav_eval.evaluation.run_folder import read_results
from imaginenav_eval.evaluation.runner import run_eval
from imaginenav_eval.evaluation.selection import limit_indices, select_episodes


def bench_eval(*, episodes: int = 20, workers: int = 2, w2i=None, pointnav=None, controllers=("learned", "geometric"),
               size: int = 128, max_steps: int = 500, vlm_latency_s: float = 2.0, progress: bool = False,
               keep: str | None = None) -> dict:
    """Episodes per minute of whole evaluations (worker start-up included) on ``--limit episodes`` of
    grid-val, for the offline planner + oracle NVS with each controller; and what 1,000 episodes cost
    here and with a remote VLM (planner calls per episode × ``vlm_latency_s``).

    Wall-clock figures depend on what else runs on the machine, so each row also gives the CPU seconds
    per episode (the episode's thread; the renderer runs in it) and the episodes/minute that means on
    ``workers`` idle cores (``60 · workers / cpu_s``)."""
    import shutil
    import tempfile

    from imaginenav_eval.agent.types import AgentOptions

    eps, source = select_episodes(split="grid-val", task="all")
    indices = limit_indices(len(eps), episodes)
    rows = []
    for ctrl in controllers:
        if ctrl == "learned" and not pointnav:
            rows.append({"config": f"offline planner + oracle NVS + {ctrl} controller",
                         "skipped": "no --pointnav checkpoint given"})
            continue
        spec = AgentOptions(imagination="where2imagine" if w2i else "uniform", nvs="oracle", planner="offline",
                         controller=ctrl, memory="global", memory_encoder="w2i" if w2i else "stats",
                         w2i=str(w2i) if w2i else None, pointnav=str(pointnav) if pointnav else None)
        validate_spec(spec)
        cfg = RunOptions(spec=spec.to_json(), source=source, size=size, max_steps=max_steps)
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
        rows.append({
            "config": f"{spec.imagination} imagination + offline planner + oracle NVS + {ctrl} controller",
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
        })
    return {"benchmark": "eval", "split": "grid-val", "episodes": len(indices), "size": size, "rows": rows,
            "note": ("VLM estimate: planner calls/episode x the stated latency per call, one call at a time, "
                     "plus the local cost; --concurrency K divides the VLM part by about K")}
