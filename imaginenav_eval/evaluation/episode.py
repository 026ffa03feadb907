"""One episode: the agent on its stripped inputs, the env's metrics, the trace in the floor frame, the
optional video; the result line it returns."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from imaginenav_eval.evaluation.selection import episode_seed


def _floor_pose(start_pose, pose) -> list:
    from imaginenav_eval.agent.sim_bridge import odom_to_floor

    p = np.asarray(pose, np.float64).ravel()
    if p.shape[0] == 2:
        p = np.array([p[0], p[1], math.pi / 2])
    return [round(float(v), 4) for v in odom_to_floor(start_pose, p[:3])]


def trace_to_floor(start_pose, trace: dict | None) -> dict | None:
    """The agent's trace (odometry frame) in the floor frame, for maps: path, cycles, keyframes."""
    if not isinstance(trace, dict):
        return None
    out = {"path": [], "cycles": [], "keyframes": []}
    for p in trace.get("path") or []:
        out["path"].append(_floor_pose(start_pose, p))
    for c in trace.get("cycles") or []:
        opts = [_floor_pose(start_pose, o) for o in (c.get("options") or [])]
        cyc = {"options": opts, "choice": c.get("choice"), "reason": str(c.get("reason", ""))[:300]}
        for k in ("step", "pose"):
            if c.get(k) is not None:
                cyc[k] = c[k] if k == "step" else _floor_pose(start_pose, c[k])
        out["cycles"].append(cyc)
    for kf in trace.get("keyframes") or []:
        if kf.get("pose") is None:
            continue
        out["keyframes"].append({"step": kf.get("step"), "tier": kf.get("tier"),
                                 "pose": _floor_pose(start_pose, kf["pose"])})
    return out


def _jsonable(obj):
    from imaginenav_data.cards import _jsonable as j

    obj = j(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else (1e9 if obj > 0 else -1e9)
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_jsonable(v) for v in obj]
    return obj


def _num(info: dict, *names, default=None):
    for n in names:
        v = info.get(n)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return v
    return default


def run_episode(env, agent, ep, index: int, spec_seed: int, video_path=None) -> dict:
    """Play one episode with ``agent``; returns its result line (a JSON-able dict)."""
    import random

    from imaginenav_eval.agent.sim_bridge import episode_inputs

    s = episode_seed(spec_seed, ep.scene_id, ep.episode_id)
    random.seed(s)
    np.random.seed(s)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(s)
    if callable(getattr(agent, "seed", None)):
        agent.seed(s)
    t0, c0 = time.perf_counter(), time.thread_time()
    env.noise_seed = spec_seed  # the simulator's noise (if any): seeded from the run's seed and the episode
    obs = env.reset(ep)
    # the agent gets what its components declare, nothing more: stripped observations and panoramas,
    # a goal without the privileged fields, and a handle that raises unless it declared the simulator
    inputs = episode_inputs(env, agent, ep, obs)
    goal = inputs.goal
    obs = inputs.observe(obs)
    agent.reset(goal, inputs.sensors, inputs.handle)
    before = _planner_stats(agent)  # after reset: right whether the planner's stats count per episode or per run
    frames = [] if video_path is not None else None
    restore = _capture_options(agent) if frames is not None else None
    done = False
    try:
        while not done:
            action = agent.act(obs)
            if frames is not None:
                frames.append(_video_frame(obs, agent, goal))
            obs, _, done, _ = env.step(int(action))
            obs = inputs.observe(obs)
    finally:
        if restore is not None:
            restore()
    m = env.metrics()
    info = dict(agent.episode_info() or {})
    trace = info.pop("trace", None)
    rec = {
        "index": int(index),
        "scene_id": ep.scene_id,
        "episode_id": ep.episode_id,
        "task": ep.task,
        "category": ep.object_category,
        "goal_object_ids": [int(i) for i in ep.goal_object_ids],
        "goal_object_id": None if ep.goal_object_id is None else int(ep.goal_object_id),
        "success": float(m["success"]),
        "spl": round(float(m["spl"]), 6),
        "soft_spl": round(float(m["soft_spl"]), 6),
        "distance_to_goal": round(float(m["distance_to_goal"]), 4) if math.isfinite(m["distance_to_goal"]) else None,
        "steps": int(m["steps"]),
        "collisions": int(m["collisions"]),
        "path_length": round(float(m["path_length"]), 4),
        "shortest_path_length": round(float(m["shortest_path_length"]), 4),
        "called_stop": bool(m["called_stop"]),
        "planning_cycles": _num(info, "planning_cycles", "cycles", default=0),
        "planner_calls": _num(info, "planner_calls", "vlm_calls", default=0),
        "planner_latency_s": _num(info, "planner_latency_s", "planner_latency", default=0.0),
        "prompt_tokens": _num(info, "prompt_tokens", default=0),
        "completion_tokens": _num(info, "completion_tokens", default=0),
        "planner_fallbacks": _num(info, "planner_fallbacks", "fallbacks", default=0),
        "keyframes": _num(info, "keyframes", "keyframe_count", default=0),
        "components": info.get("components"),
        "privileged": inputs.privileged,  # what the runner granted: exactly what the components declared
        "noise": _noise_label(env),
        "info": _jsonable({k: v for k, v in info.items() if k not in ("components", "privileged")}),
        "start_pose": [round(float(v), 4) for v in env.start_pose],
        "path": [[round(float(v), 3) for v in p] for p in env.trajectory],
        "trace": trace_to_floor(env.start_pose, trace),
        "wall_s": round(time.perf_counter() - t0, 3),
        "cpu_s": round(time.thread_time() - c0, 3),  # this thread's CPU time (rendering runs in it too)
    }
    after = _planner_stats(agent)
    if before is not None and after is not None:  # this episode's share of the planner's counters
        for field, key in (("planner_calls", "calls"), ("prompt_tokens", "prompt_tokens"),
                           ("completion_tokens", "completion_tokens"), ("planner_fallbacks", "fallbacks"),
                           ("planner_latency_s", "latency_s_sum")):
            if isinstance(after.get(key), (int, float)) and isinstance(before.get(key), (int, float)):
                v = after[key] - before[key]
                rec[field] = round(v, 4) if isinstance(v, float) else v
    if frames:
        _write_video(video_path, frames)
        rec["video"] = str(Path(video_path).name)
    return rec


def _noise_label(env) -> str:
    noise = getattr(getattr(env, "config", None), "noise", None)
    return "none" if noise is None else noise.label()


def _planner_stats(agent) -> dict | None:
    pl = getattr(agent, "planner", None)
    fn = getattr(pl, "stats", None)
    if not callable(fn):
        return None
    st = fn()
    return dict(st) if isinstance(st, dict) else None


# ------------------------------------------------------------------ video


def _capture_options(agent):
    """Keep the imagined options of each cycle for the video: wraps the agent's ``nvs.fill(options, ...)``
    (the ImagineNav++ agent's NVS step) for one episode; returns the function that undoes it."""
    nvs = getattr(agent, "nvs", None)
    fill = getattr(nvs, "fill", None)
    if not callable(fill):
        return None

    def capture(options, *a, **k):
        res = fill(options, *a, **k)
        agent._video_options = list(options)
        return res

    nvs.fill = capture

    def restore():
        del nvs.fill  # the instance attribute goes; the class's method is back
        agent._video_options = None

    return restore


def _video_frame(obs, agent, goal) -> np.ndarray:
    """Observation on the left; the current cycle's imagined options (chosen one framed) or the
    goal image beside it."""
    import cv2

    rgb = obs["rgb"]
    h, w = rgb.shape[:2]
    opts = getattr(agent, "_video_options", None) or []
    cyc = getattr(agent, "_cycle", None)
    chosen = cyc.get("choice") if isinstance(cyc, dict) else None
    tiles = []
    for k, o in enumerate(list(opts)[:6]):
        img = getattr(o, "rgb", None)
        if img is not None:
            t = cv2.resize(np.asarray(img, np.uint8), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            if k == chosen:
                cv2.rectangle(t, (0, 0), (t.shape[1] - 1, t.shape[0] - 1), (230, 0, 120), 2)
            tiles.append(t)
    side = np.full((h, w * 3 // 2, 3), 255, np.uint8)
    if tiles:
        for k, t in enumerate(tiles):
            r, c = divmod(k, 3)
            side[r * (h // 2):(r + 1) * (h // 2), c * (w // 2):(c + 1) * (w // 2)] = t
    elif goal.image is not None:
        side[:, :w] = cv2.resize(goal.image, (w, h))
    return np.concatenate([rgb, side], axis=1)


def _write_video(path, frames, fps: int = 10) -> None:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(np.ascontiguousarray(f[:, :, ::-1]))
    vw.release()
    os.replace(tmp, path)
