"""The episode runner behind ``imaginenav eval``: workers, resume, shards, per-episode results.

A run folder ``RUN/`` holds

* ``config.json``   — the run's configuration (agent spec, episode source, simulator settings, shard)
  and its digest; a rerun with other options into the same folder is refused; and its provenance
  (toolkit version, code digest, SHA-256 of the checkpoints it reads: :mod:`provenance`): finished
  episodes that other code or checkpoints made are refused too, or kept with ``--accept-stale``,
  which config.json records (``stale_accepted``) and every summary then shows;
* ``episodes.json.gz`` — the episodes this run evaluates (the selection, after ``--limit`` and
  ``--shard``); workers read it once and then get episode *ids* only;
* ``results.jsonl`` — one JSON line per finished episode, appended (flush + fsync) as episodes finish,
  so a killed run loses at most the episodes in flight; a rerun skips the finished
  (scene, episode) pairs; ``errors.jsonl`` — episodes whose agent raised (retried by a rerun);
* ``summary.json`` / ``summary.md`` / ``summary.png`` / ``card.json`` and ``maps/`` (:mod:`report`).

Parallelism. ``-j N`` starts N worker processes with the **spawn** start method: the parent may hold
torch (the checkpoint checks load it), OpenCV and tqdm threads, and forking a multi-threaded process
can deadlock the child (Python 3.12 warns about it); every worker builds its own :class:`NavEnv` and
agent once, so the price of spawn is one import per worker, paid once per run. ``--concurrency K``
(for the ``vlm`` planner, whose episodes wait on a server) runs K episodes in threads of one process,
each thread with its own env and agent (the renderer keeps one GL context per thread).

Determinism. Every episode is seeded on its own (from the spec's seed and the episode's ids), so the
results do not depend on ``-j``, on the order episodes finish in, or on resuming. Summaries order
episodes by their index in the full episode list, so a resumed, a sharded-and-merged and an
uninterrupted run give byte-identical summaries.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError, first_line


RESULTS = "results.jsonl"
ERRORS = "errors.jsonl"
CONFIG = "config.json"
EPISODES = "episodes.json.gz"

def choices() -> dict:
    """Every option's values, read from the component families' tables (live: an entry added to a
    table is a choice at once)."""
    from imaginenav_eval.agent.controller import CONTROLLERS
    from imaginenav_eval.agent.detector import DETECTORS
    from imaginenav_eval.agents import AGENTS
    from imaginenav_eval.agent.imagination import IMAGINATIONS
    from imaginenav_eval.agent.memory import MEMORIES
    from imaginenav_eval.agent.nvs import NVS_KINDS
    from imaginenav_eval.agent.planners import PLANNERS

    return {
        "agent": tuple(AGENTS),
        "imagination": tuple(IMAGINATIONS),
        "nvs": tuple(NVS_KINDS),  # or module:callable
        "memory": tuple(MEMORIES),
        "planner": tuple(PLANNERS),
        "controller": tuple(CONTROLLERS),
        "detector": tuple(DETECTORS),
        "memory_encoder": ("w2i", "stats"),  # or a path to local DINOv2 weights
    }

EVAL_TASKS = ("objectnav", "insinav")


# ====================================================================== configuration


@dataclasses.dataclass
class RunConfig:
    """Everything that decides an episode's outcome (the digest covers exactly this)."""

    spec: dict  # AgentSpec.to_json()
    source: dict  # where the episodes come from (file + sha256, split, seeds; task filter)
    size: int = 128
    max_steps: int = 500
    shard: tuple[int, int] | None = None  # (i, n), 0 <= i < n

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["shard"] = list(self.shard) if self.shard else None
        return d

    def digest(self, with_shard: bool = True) -> str:
        d = self.to_json()
        if not with_shard:
            d["shard"] = None
        return hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` with 0 <= i < n (Slurm's 0-based array index), e.g. ``--shard 0/4``."""
    if text is None:
        return None
    import re

    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not m:
        raise UserError(f"--shard {text!r}: expected I/N with 0 <= I < N, e.g. 0/4")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard {text!r}: need 0 <= I < N (shards are numbered from 0, like Slurm array ids)")
    return (i, n)


def validate_spec(spec) -> None:
    """One-line errors for unknown option values (before anything starts)."""
    names = {"agent": "--agent", "imagination": "--imagination", "nvs": "--nvs", "memory": "--memory",
             "planner": "--planner", "controller": "--controller", "detector": "--detector",
             "memory_encoder": "--memory-encoder"}
    allowed = choices()
    for field, opt in names.items():
        v = getattr(spec, field)
        if v in allowed[field]:
            continue
        if field == "nvs" and ":" in v:
            from imaginenav_eval.agent.nvs import load_plugin

            load_plugin(v)  # the import the NVS will make: a one-line error if it fails
            continue
        if field == "memory_encoder" and Path(v).exists():
            continue
        extra = {"nvs": " or module:callable", "memory_encoder": " or a path to local DINOv2 weights"}.get(field, "")
        raise UserError(f"{opt} {v!r}: choose one of {', '.join(allowed[field])}{extra}")
    if spec.cycle_steps < 1:
        raise UserError(f"--cycle-steps {spec.cycle_steps}: must be at least 1")
    if not (spec.uniform_distance > 0 and math.isfinite(spec.uniform_distance)):
        raise UserError(f"--uniform-distance {spec.uniform_distance}: must be a positive number of metres")
    if spec.seed < 0:
        raise UserError(f"--seed {spec.seed}: seeds are non-negative integers")
    if spec.planner_inputs not in ("full", "vlm"):
        raise UserError(f"--planner-inputs {spec.planner_inputs!r}: choose full or vlm")
    if spec.planner_inputs != "full" and spec.planner != "offline":
        raise UserError(f"--planner-inputs {spec.planner_inputs}: an option of the offline planner "
                        f"(--planner is {spec.planner})")
    if spec.agent == "imaginenav":
        if spec.imagination == "where2imagine" and not spec.w2i:
            raise UserError("--w2i: --imagination where2imagine needs a Where2Imagine checkpoint "
                            "(imaginenav train where2imagine), or choose --imagination uniform|none")
        if not spec.w2i and spec.memory != "none" and spec.memory_encoder == "w2i":
            raise UserError("--w2i: --memory-encoder w2i (the default) embeds with the Where2Imagine backbone and "
                            "needs its checkpoint, or choose --memory-encoder stats or a DINOv2 path")
        if spec.controller == "learned" and not spec.pointnav:
            raise UserError("--pointnav: --controller learned needs a PointNav checkpoint "
                            "(imaginenav train pointnav), or choose --controller geometric|oracle")
    for opt, path, kind in (("--w2i", spec.w2i, "where2imagine"), ("--pointnav", spec.pointnav, "pointnav")):
        if path:
            check_checkpoint(path, kind, opt)


def check_checkpoint(path: str, kind: str, option: str) -> None:
    """A missing checkpoint, or one of the other model kind, is a one-line error naming the option."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{option} {path}: no such checkpoint (a run folder or a .safetensors file)")
    try:
        from imaginenav_train.checkpoints import load_checkpoint
    except ImportError:
        raise UserError(f"{option} {path}: cannot read checkpoints: imaginenav_train.checkpoints is not "
                        "available in this installation") from None
    try:
        load_checkpoint(p, kind)
    except UserError as exc:
        msg = first_line(exc)
        raise UserError(msg if msg.startswith(str(path)) else f"{option} {path}: {msg}") from None


# ====================================================================== episodes


def select_episodes(episodes_file=None, split=None, seeds=None, task: str = "all", per_scene: int | None = None,
                    progress: bool = False):
    """The full episode list of a source, filtered by task; returns (episodes, source dict).

    ``task``: objectnav | insinav | all (= objectnav + insinav; PointNav episodes belong to
    ``imaginenav eval pointnav``). The list order is the file's (or the split's) order; an episode's
    index in it is its canonical place in every summary.
    """
    from imaginenav_eval.sim import GENERATOR_VERSION
    from imaginenav_eval.sim.episodes import generate_split_episodes, load_episodes

    if task not in (*EVAL_TASKS, "all"):
        raise UserError(f"--task {task!r}: choose objectnav, insinav or all")
    given = [n for n, v in (("--episodes", episodes_file), ("--split", split), ("--seeds", seeds)) if v is not None]
    if len(given) != 1:
        raise UserError("give exactly one episode source: --episodes FILE, --split NAME or --seeds A..B"
                        + (f" (got {' and '.join(given)})" if given else ""))
    tasks = EVAL_TASKS if task == "all" else (task,)
    if episodes_file is not None:
        path = Path(episodes_file)
        eps = load_episodes(path)
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        source = {"episodes_file": str(path), "sha256": sha}
        kept = [e for e in eps if e.task in tasks]
        if not kept:
            have = sorted({e.task for e in eps})
            raise UserError(f"{path}: no {'/'.join(tasks)} episodes (the file holds {', '.join(have) or 'none'})")
    else:
        from imaginenav_eval.splits import episodes_checksum, load_split, parse_seed_range

        if split is not None:
            sp = load_split(split)
            if sp.generator_version != GENERATOR_VERSION:
                raise UserError(f"{sp.path}: field 'generator_version' is {sp.generator_version!r} but the simulator "
                                f"is {GENERATOR_VERSION!r}")
            house_seeds, per = sp.seeds, dict(sp.episodes_per_scene)
            ep_seed = sp.episode_seed
            source = {"split": sp.name}
        else:
            house_seeds = parse_seed_range(seeds)
            per = {"objectnav": 10, "insinav": 5}
            ep_seed = 0
            source = {"seeds": seeds}
        if per_scene is not None:
            if per_scene < 1:
                raise UserError(f"--per-scene {per_scene}: must be positive")
            per = {t: per_scene for t in per}
            source["per_scene"] = per_scene
        gen_tasks = {t: per.get(t, 10 if split is None else 0) for t in tasks}
        gen_tasks = {t: n for t, n in gen_tasks.items() if n > 0}
        if not gen_tasks:
            raise UserError(f"--split {split}: has no {'/'.join(tasks)} episodes")
        full_split = split is not None and per_scene is None
        if full_split:  # generate every task of the split, so its checksum can be checked
            gen_tasks_all = dict(per)
        else:
            gen_tasks_all = gen_tasks
        eps, houses, _ = generate_split_episodes(house_seeds, gen_tasks_all, ep_seed, progress=progress)
        if full_split and sp.checksums.get("episodes"):
            checksum = episodes_checksum([e.to_json(houses[e.seed]) for e in eps])
            if checksum != sp.checksums["episodes"]:
                raise UserError(f"{sp.path}: the generator now gives different episodes than the split recorded "
                                f"(sha256 {checksum[:12]} != {sp.checksums['episodes'][:12]})")
        kept = [e for e in eps if e.task in gen_tasks]
        source["episode_seed"] = ep_seed
        source["generator_version"] = GENERATOR_VERSION
    source["task"] = task
    keys = [(e.scene_id, e.episode_id) for e in kept]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise UserError(f"{source.get('episodes_file', 'episodes')}: episode {dup[1]} of {dup[0]} appears twice")
    return kept, source


def limit_indices(n_total: int, limit: int | None) -> list[int]:
    """``--limit N``: N indices spread evenly over the list (so a subset covers houses and tasks)."""
    if limit is None or limit >= n_total:
        return list(range(n_total))
    if limit < 1:
        raise UserError(f"--limit {limit}: must be positive")
    return sorted({int(i * n_total // limit) for i in range(limit)})


def shard_indices(indices: list[int], shard) -> list[int]:
    """``--shard i/n``: every n-th episode of the (limited) list starting at i — deterministic, balanced."""
    if shard is None:
        return list(indices)
    i, n = shard
    return [idx for k, idx in enumerate(indices) if k % n == i]


def episode_key(scene_id: str, episode_id: str) -> str:
    return f"{scene_id}::{episode_id}"


def episode_seed(seed: int, scene_id: str, episode_id: str) -> int:
    h = hashlib.sha256(f"{seed}|{scene_id}|{episode_id}".encode()).digest()
    return int.from_bytes(h[:4], "little")


# ====================================================================== agents


def build_agent(spec):
    """The agent of ``spec`` (:func:`imaginenav_eval.agents.make_agent`)."""
    from imaginenav_eval.agents import make_agent

    return make_agent(spec)


def spec_from_json(d: dict):
    from imaginenav_eval.agent.types import AgentSpec

    fields = {f.name for f in dataclasses.fields(AgentSpec)}
    return AgentSpec(**{k: v for k, v in d.items() if k in fields})


# ====================================================================== one episode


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


# ====================================================================== workers

_W: dict = {}
_TLS = threading.local()


def _exit_with_parent() -> None:
    """A worker whose parent died (kill -9, a cluster job cancelled) exits at once instead of running
    the episodes still queued for it: their results would have nowhere to go."""
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(2.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="imaginenav-parent-watch", daemon=True).start()


def _worker_init(run_dir: str, cfg_json: dict, video_keys: frozenset) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "0")
    if multiprocessing_child():
        _exit_with_parent()
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # one process per core (read when torch loads)
            os.environ.setdefault(var, "1")
    from imaginenav_eval.sim.episodes import load_episodes

    eps = load_episodes(Path(run_dir) / EPISODES)
    idx = json.loads((Path(run_dir) / ".index.json").read_text())
    _W.update(run_dir=Path(run_dir), cfg=cfg_json, video_keys=video_keys,
              episodes={episode_key(e.scene_id, e.episode_id): (e, idx[episode_key(e.scene_id, e.episode_id)])
                        for e in eps})


def _thread_state():
    """This thread's env and agent, built once."""
    st = getattr(_TLS, "state", None)
    if st is None:
        from imaginenav_eval.sim.env import NavEnv

        cfg = _W["cfg"]
        spec = spec_from_json(cfg["spec"])
        env = NavEnv(width=cfg["size"], height=cfg["size"], max_steps=cfg["max_steps"],
                     outputs=("rgb", "depth", "semantic", "instance"))
        st = _TLS.state = {"env": env, "agent": build_agent(spec), "seed": spec.seed}
        if multiprocessing_child() and "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    return st


def multiprocessing_child() -> bool:
    import multiprocessing as mp

    return mp.parent_process() is not None


def _run_key(key: str) -> dict:
    ep, index = _W["episodes"][key]
    video = None
    if key in _W["video_keys"]:
        video = _W["run_dir"] / "videos" / f"{index:05d}_{ep.episode_id}.mp4"
    try:
        st = _thread_state()
        return run_episode(st["env"], st["agent"], ep, index, st["seed"], video_path=video)
    except Exception as exc:  # an agent bug must not end the run: recorded, retried by a rerun
        import traceback

        rec = {"error": f"{type(exc).__name__}: {first_line(exc)}", "index": index, "scene_id": ep.scene_id,
               "episode_id": ep.episode_id, "traceback": traceback.format_exc()[-4000:]}
        if getattr(exc, "fatal", False):  # every episode would fail alike (a VLM server refusing the key): stop
            rec["fatal"] = True
        return rec


# ====================================================================== results files


def read_results(run_dir) -> dict[str, dict]:
    """Finished episodes of a run folder by key; a torn last line (killed mid-write) is ignored."""
    path = Path(run_dir) / RESULTS
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    with open(path, "rb") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if isinstance(rec, dict) and "scene_id" in rec and "episode_id" in rec:
                out[episode_key(rec["scene_id"], rec["episode_id"])] = rec
    return out


def _repair_tail(path: Path) -> None:
    """Cut a torn last line (no newline at the end) so that appends start on a fresh line."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as fh:
        data = fh.read()
        if data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        fh.truncate(cut)


class _Appender:
    def __init__(self, path: Path):
        _repair_tail(path)
        self.fh = open(path, "a", encoding="utf-8")

    def write(self, rec: dict) -> None:
        self.fh.write(json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()


# ====================================================================== the run

try:
    from concurrent.futures.process import BrokenProcessPool as BrokenProcessPoolError
except ImportError:  # pragma: no cover
    BrokenProcessPoolError = RuntimeError


def prepare_run_dir(out, cfg: RunConfig, overwrite: bool, accept_stale: bool = False) -> bool:
    """Create or reopen ``out``; returns True when resuming. Other options in ``out`` are refused, and
    so are finished episodes that other code or checkpoints made (:mod:`provenance`), unless
    ``accept_stale``: then they are kept, and config.json records that (the summaries show it)."""
    import shutil

    from imaginenav_data.cards import write_json
    from imaginenav_eval.provenance import run_provenance

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder (the run output is a folder)")
    cfg_path = out / CONFIG
    if out.exists() and overwrite:
        shutil.rmtree(out)
    elif out.exists() and cfg_path.exists():
        try:
            old = json.loads(cfg_path.read_text())
        except (OSError, json.JSONDecodeError):
            raise UserError(f"{cfg_path}: unreadable run config (pass --overwrite to start the run afresh)") from None
        if old.get("digest") != cfg.digest():
            diff = _config_diff(old.get("config", {}), cfg.to_json())
            raise UserError(f"{out}: holds a run with other options (differs in {diff}); choose another --out, "
                            "or pass --overwrite to replace it")
        stale = stale_results(out, cfg, old)
        if stale is not None:
            prov, n, changes = stale
            from imaginenav_eval.provenance import stale_line, stale_record

            if n and not accept_stale:
                raise UserError(stale_line(out, n, changes, "pass --overwrite to start afresh or --accept-stale "
                                                            "to keep them"))
            if n:
                old.setdefault("stale_accepted", []).append(stale_record(changes, n))
            write_json(cfg_path, {**old, "provenance": prov})  # what makes the episodes from now on
        return True
    elif out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not an eval run folder (pass --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    write_json(cfg_path, {"digest": cfg.digest(), "base_digest": cfg.digest(with_shard=False),
                          "config": cfg.to_json(), "provenance": run_provenance(cfg.spec)})
    return False


def stale_results(out, cfg: RunConfig, recorded: dict | None = None):
    """None when the run folder ``out``'s recorded provenance is the current one for ``cfg``; else
    (current provenance, finished episodes in the folder, what changed)."""
    from imaginenav_eval.provenance import provenance_changes, run_provenance

    if recorded is None:
        try:
            recorded = json.loads((Path(out) / CONFIG).read_text())
        except (OSError, json.JSONDecodeError):
            recorded = {}
    prov = run_provenance(cfg.spec)
    changes = provenance_changes(recorded.get("provenance"), prov)
    if not changes:
        return None
    return prov, len(read_results(out)), changes


def _config_diff(a: dict, b: dict, prefix: str = "") -> str:
    keys = sorted(set(a) | set(b))
    diffs = []
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            sub = _config_diff(va, vb, f"{prefix}{k}.")
            if sub:
                diffs.append(sub)
        elif va != vb:
            diffs.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return "; ".join(diffs)[:400]


@dataclasses.dataclass
class RunOutcome:
    summary: dict
    finished: int
    selected: int
    errors: int
    interrupted: bool
    wall_s: float
    ran: int
    stopped: str | None = None  # why the run stopped early (an episode's fatal error)


def run_eval(out, cfg: RunConfig, episodes, indices: list[int], *, workers: int = 1, concurrency: int = 1,
             overwrite: bool = False, progress: bool = True, maps: int = 6, video: int = 0,
             agent=None, accept_stale: bool = False) -> RunOutcome:
    """Evaluate ``episodes[i] for i in indices`` into the run folder ``out`` (resuming when it holds
    this run; ``accept_stale``: even when other code or checkpoints made its finished episodes, see
    :func:`prepare_run_dir`). Always ends by writing the summary of what finished (Ctrl-C included)."""
    from tqdm import tqdm

    from imaginenav_data.cards import write_json
    from imaginenav_eval.sim.episodes import save_episodes

    out = Path(out)
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    if concurrency < 1:
        raise UserError(f"--concurrency {concurrency}: must be at least 1")
    if concurrency > 1 and workers > 1:
        raise UserError("--concurrency K runs K episodes in threads of one process (for a VLM server); "
                        "use it with -j 1")
    resumed = prepare_run_dir(out, cfg, overwrite, accept_stale)
    selected = [episodes[i] for i in indices]
    keys = [episode_key(e.scene_id, e.episode_id) for e in selected]
    index_of = {k: i for k, i in zip(keys, indices)}
    save_episodes(out / EPISODES, selected, split=cfg.source.get("split"))
    write_json(out / ".index.json", index_of)
    done = {k: r for k, r in read_results(out).items() if k in index_of}
    todo = [k for k in keys if k not in done]
    video_keys = frozenset(keys[:video]) if video else frozenset()
    t0 = time.perf_counter()
    errors: dict[str, dict] = {}
    interrupted = False
    appender = _Appender(out / RESULTS)
    err_app = _Appender(out / ERRORS)
    n_ok = sum(r["success"] for r in done.values())
    bar = tqdm(total=len(keys), initial=len(done), desc=f"eval {cfg.spec['agent']}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    if done:
        bar.set_postfix(SR=f"{n_ok / len(done):.2f}")
    ran = 0
    stopped = None

    def handle(rec):
        nonlocal n_ok, ran, stopped
        k = episode_key(rec["scene_id"], rec["episode_id"])
        if "error" in rec:
            errors[k] = rec
            err_app.write(rec)
            if rec.get("fatal"):  # the run stops (RunOutcome.stopped: the caller reports it, once)
                stopped = stopped or rec["error"]
            else:
                bar.write(f"imaginenav: warning: episode {rec['episode_id']} ({rec['scene_id']}): {rec['error']}")
        else:
            appender.write(rec)
            done[k] = rec
            n_ok += rec["success"]
            ran += 1
        bar.update(1)
        bar.set_postfix(SR=f"{n_ok / max(len(done), 1):.2f}", errors=len(errors))

    pool = None
    import signal

    old_term = None
    if threading.current_thread() is threading.main_thread():  # a scheduler's cancel (SIGTERM) ends like Ctrl-C
        def _on_term(signum, frame):
            raise KeyboardInterrupt

        old_term = signal.signal(signal.SIGTERM, _on_term)
    try:
        if todo:
            _W.clear()
            _worker_init(str(out), cfg.to_json(), video_keys)
            if workers == 1 and concurrency == 1:
                if agent is not None:  # the agent the caller already built (to check its options)
                    from imaginenav_eval.sim.env import NavEnv

                    _TLS.state = {"env": NavEnv(width=cfg.size, height=cfg.size, max_steps=cfg.max_steps,
                                                outputs=("rgb", "depth", "semantic", "instance")),
                                  "agent": agent, "seed": cfg.spec["seed"]}
                for k in todo:
                    handle(_run_key(k))
                    if stopped:
                        break
            else:
                from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait

                if concurrency > 1:
                    pool = ThreadPoolExecutor(max_workers=concurrency)
                    n_flight = concurrency
                else:
                    import multiprocessing as mp

                    wcfg = json.loads(json.dumps(cfg.to_json()))
                    if wcfg["spec"].get("vlm", {}).get("rate_limit"):  # --vlm-rate is for the whole run
                        wcfg["spec"]["vlm"]["rate_limit"] = wcfg["spec"]["vlm"]["rate_limit"] / workers
                    if wcfg["spec"].get("vlm", {}).get("max_calls") is not None:  # so is --vlm-max-calls:
                        wcfg["spec"]["vlm"]["max_calls"] = int(wcfg["spec"]["vlm"]["max_calls"]) // workers  # never more in all
                    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                               initializer=_worker_init, initargs=(str(out), wcfg, video_keys))
                    n_flight = 2 * workers
                it = iter(todo)
                pending = set()
                for k in it:
                    pending.add(pool.submit(_run_key, k))
                    if len(pending) >= n_flight:
                        break
                while pending:
                    fin, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in fin:
                        handle(f.result())
                        nxt = None if stopped else next(it, None)
                        if nxt is not None:
                            pending.add(pool.submit(_run_key, nxt))
                    if stopped:  # submit nothing more, cancel what has not started, keep what finishes
                        pending = {f for f in pending if not f.cancel()}
    except KeyboardInterrupt:
        interrupted = True
    except BrokenProcessPoolError as exc:  # a worker died (killed, out of memory): keep what finished
        interrupted = True
        print(f"imaginenav: warning: a worker process died ({first_line(exc)}); stopping the run", file=sys.stderr)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if pool is not None:
            pool.shutdown(wait=not interrupted, cancel_futures=True)
        bar.close()
        appender.close()
        err_app.close()
        st = getattr(_TLS, "state", None)
        if st is not None:
            st["env"].close()
            _TLS.state = None
    wall = time.perf_counter() - t0
    from imaginenav_eval.report import write_run_report

    done = {k: r for k, r in read_results(out).items() if k in index_of}  # the file is the truth (Ctrl-C mid-update)
    summary = write_run_report(out, cfg, [done[k] for k in keys if k in done], total=len(keys),
                               errors=len(errors), interrupted=interrupted, maps=maps, stopped=stopped,
                               timing={"wall_s": round(wall, 2), "episodes_run": ran, "workers": workers,
                                       "concurrency": concurrency, "resumed": resumed})
    return RunOutcome(summary, len(done), len(keys), len(errors), interrupted, wall, ran, stopped)


# ====================================================================== bench eval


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

    from imaginenav_eval.agent.types import AgentSpec

    eps, source = select_episodes(split="grid-val", task="all")
    indices = limit_indices(len(eps), episodes)
    rows = []
    for ctrl in controllers:
        if ctrl == "learned" and not pointnav:
            rows.append({"config": f"offline planner + oracle NVS + {ctrl} controller",
                         "skipped": "no --pointnav checkpoint given"})
            continue
        spec = AgentSpec(imagination="where2imagine" if w2i else "uniform", nvs="oracle", planner="offline",
                         controller=ctrl, memory="global", memory_encoder="w2i" if w2i else "stats",
                         w2i=str(w2i) if w2i else None, pointnav=str(pointnav) if pointnav else None)
        validate_spec(spec)
        cfg = RunConfig(spec=spec.to_json(), source=source, size=size, max_steps=max_steps)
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
