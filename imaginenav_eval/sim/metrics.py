"""Navigation metrics with habitat-lab's definitions (Success, SPL, SoftSPL, DistanceToGoal).

For one episode with shortest-path length ``l`` (geodesic from the start to the nearest goal
view point), agent path length ``p`` (sum of the distances actually moved) and final geodesic
distance to the goal ``d_T``:

    success  = STOP was called and d_T <= success_distance
    SPL      = success * l / max(p, l)
    SoftSPL  = max(0, 1 - d_T / l) * l / max(p, l)

With ObjectNav view points lying within 1.0 m of the object, "d_T <= 0.1 m to a view point"
is Habitat's (and the paper's) "stopped within 1 m of the target object".
"""

from __future__ import annotations

import math

import numpy as np


def spl(success: bool, shortest: float, path_length: float) -> float:
    if not success:
        return 0.0
    if shortest <= 0:
        return 1.0
    return float(shortest / max(path_length, shortest))


def soft_spl(distance_to_goal: float, shortest: float, path_length: float) -> float:
    if shortest <= 0:
        return 1.0
    if not math.isfinite(distance_to_goal):
        return 0.0
    soft_success = max(0.0, 1.0 - distance_to_goal / shortest)
    return float(soft_success * shortest / max(path_length, shortest))


def episode_metrics(*, called_stop: bool, distance_to_goal: float, start_distance: float, path_length: float,
                    steps: int, collisions: int, success_distance: float = 0.1) -> dict:
    success = bool(called_stop and distance_to_goal <= success_distance)
    return {
        "success": float(success),
        "spl": spl(success, start_distance, path_length),
        "soft_spl": soft_spl(distance_to_goal, start_distance, path_length),
        "distance_to_goal": float(distance_to_goal),
        "path_length": float(path_length),
        "shortest_path_length": float(start_distance),
        "steps": int(steps),
        "collisions": int(collisions),
        "called_stop": bool(called_stop),
    }


def path_length(positions) -> float:
    xy = np.asarray(positions, np.float64)[:, :2]
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


def aggregate(per_episode: list[dict], keys=("success", "spl", "soft_spl", "distance_to_goal", "steps", "collisions"),
              n_boot: int = 2000, seed: int = 0, ci: float = 0.95) -> dict:
    """Mean of each metric with a percentile-bootstrap confidence interval (seeded)."""
    out = {"episodes": len(per_episode)}
    if not per_episode:
        return out
    rng = np.random.default_rng(seed)
    n = len(per_episode)
    idx = rng.integers(n, size=(n_boot, n))
    lo_q, hi_q = (1 - ci) / 2, 1 - (1 - ci) / 2
    for k in keys:
        vals = np.asarray([float(e[k]) for e in per_episode], np.float64)
        finite = np.where(np.isfinite(vals), vals, np.nan)
        boots = np.nanmean(finite[idx], axis=1)
        out[k] = {
            "mean": float(np.nanmean(finite)),
            "ci_low": float(np.nanquantile(boots, lo_q)),
            "ci_high": float(np.nanquantile(boots, hi_q)),
        }
    return out
