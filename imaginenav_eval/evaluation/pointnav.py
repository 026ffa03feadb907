"""``imaginenav eval pointnav``: the PointNav policy in houses it never saw, SR and SPL with CIs.

Episodes: point goals 1-8 m (geodesic) sampled in a split's houses with the split's episode seed
(:func:`imaginenav_eval.sim.episodes.generate_split_episodes`, task ``pointnav``), or the
PointNav episodes of an episode file. The start heading is uniform, so about a third of the goals
start behind the agent (bearing beyond ±120°): the policy must turn round.

The policy sees what a robot has: the depth image and the goal from GPS+compass (the simulator's
GPS+compass are noise-free, which every result says). Each episode reports habitat-lab's success
(STOP within 0.2 m geodesic of the goal), SPL, SoftSPL, collisions, and for a failure its kind:

* ``early_stop``  STOP called farther than 0.2 m from the goal;
* ``stuck``       the step limit reached with collisions on at least 30 % of the steps;
* ``loop``        the step limit reached while revisiting states (distinct (cell, heading) states
                  fewer than half the steps: turning on the spot, oscillating);
* ``timeout``     the step limit reached otherwise (wandering).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError

SENSORS_NOTE = "depth + GPS+compass (noise-free in the simulator)"
FAILURE_KINDS = ("early_stop", "stuck", "loop", "timeout")
BEARING_BINS = (("ahead (|phi| <= 60)", 0, 60), ("side (60-120)", 60, 120), ("behind (> 120)", 120, 181))
DISTANCE_BINS = (("1-3 m", 0.0, 3.0), ("3-5 m", 3.0, 5.0), ("5-8 m", 5.0, 99.0))
# geodesic / straight-line distance: ~1 = a nearly straight path, large = a detour round walls (another room)
DETOUR_BINS = (("straight (ratio < 1.1)", 0.0, 1.1), ("detour 1.1-1.5", 1.1, 1.5), ("long detour (> 1.5)", 1.5, 1e9))


def pointnav_episodes(split: str | None = None, episodes_file=None, per_scene: int = 10, limit: int | None = None,
                      progress: bool = False, seeds=None, allow_train: bool = False):
    """PointNav episodes of a split (generated; ``seeds`` overrides its houses) or of an episode file."""
    from imaginenav_eval.evaluation.splits import load_split
    from imaginenav_eval.sim.episodes import generate_split_episodes, load_episodes

    if episodes_file is not None:
        eps = [e for e in load_episodes(episodes_file) if e.task == "pointnav"]
        if not eps:
            raise UserError(f"{episodes_file}: no pointnav episodes in this file "
                            "(make them with: imaginenav sim episodes --task pointnav ...)")
        source = {"episodes_file": str(episodes_file)}
    else:
        if per_scene <= 0:
            raise UserError(f"--per-scene {per_scene}: must be positive")
        sp = load_split(split)
        if sp.name == "grid-train" and not allow_train:
            raise UserError("--split grid-train: the policy was trained in these houses; evaluate on grid-val or "
                            "grid-test (or record DAgger data there with --dagger-out)")
        if sp.name != "grid-train" and allow_train:
            raise UserError(f"--dagger-out records training data: use --split grid-train, not {sp.name}")
        houses = sp.seeds if seeds is None else list(seeds)
        if seeds is not None and not set(houses) <= set(sp.seeds):
            raise UserError(f"--seeds: houses outside {sp.name} ({sp.seeds[0]}..{sp.seeds[-1]})")
        eps, _, _ = generate_split_episodes(houses, {"pointnav": per_scene}, sp.episode_seed, progress=progress,
                                            preset=sp.preset)
        source = {"split": sp.name, "episode_seed": sp.episode_seed, "per_scene": per_scene, "houses": len(houses),
                  "house_seeds": f"{houses[0]}..{houses[-1]}" if houses else ""}
    if limit is not None:
        if limit <= 0:
            raise UserError(f"--episodes {limit}: must be positive")
        eps = eps[:limit]
    return eps, source


def _goal_in_start_frame(ep) -> np.ndarray:
    """The goal point in the odometry frame (what a PointNav task gives at the start)."""
    from imaginenav_eval.agent.sim_bridge import floor_to_odom

    g = ep.goal_position
    return floor_to_odom(ep.start_pose, (g[0], g[1], 0.0))[:2]


def start_bearing_deg(ep) -> float:
    from imaginenav_data.poses import relative_pose

    g = ep.goal_position
    rel = relative_pose(np.asarray(ep.start_pose), np.array([g[0], g[1], 0.0]))
    return float(abs(math.degrees(math.atan2(-rel[0], rel[1]))))


def classify(m: dict, trajectory: np.ndarray, max_steps: int) -> str:
    if m["success"]:
        return "success"
    if m["called_stop"]:
        return "early_stop"
    steps = max(int(m["steps"]), 1)
    if m["collisions"] >= 0.3 * steps:
        return "stuck"
    cells = np.floor(trajectory[:, :2] / 0.25).astype(np.int64)
    heading = np.round(trajectory[:, 2] / (math.pi / 6)).astype(np.int64) % 12
    distinct = len({(int(a), int(b), int(c)) for (a, b), c in zip(cells, heading)})
    if distinct < 0.5 * steps:
        return "loop"
    return "timeout"


def play_episode(env, runner, ep, *, max_steps: int, record: bool = False, record_prefix: str = "dagger",
                 noise_seed: int = 0):
    """One episode of the policy (a :class:`~imaginenav_train.pointnav.PointNavRunner`) in ``env``: its result
    row, and with ``record`` the DAgger trajectory (every visited state, the shortest-path expert's action there
    as the label, the policy's as the executed one), else None; its episode id is ``record_prefix-<episode id>``."""
    from imaginenav_data.poses import relative_pose
    from imaginenav_data.schema import Episode
    from imaginenav_eval.agent.types import odom_pose
    from imaginenav_eval.sim.shortest_path import ShortestPathFollower

    env.noise_seed = noise_seed  # the simulator's noise, if any: seeded from it and the episode's ids
    obs = env.reset(ep)
    runner.reset()
    goal = _goal_in_start_frame(ep)
    actions = []
    done = False
    info = {}
    frames, labels = [], []
    follower = (ShortestPathFollower(env.house.navgrid, env.goal_field, stop_distance=env.success_distance * 0.5)
                if record else None)
    while not done:
        rel = relative_pose(odom_pose(obs), np.array([goal[0], goal[1], 0.0]))[:2]
        a = runner.act(obs["depth"], rel)
        if record:
            frames.append((obs["rgb"], obs["depth"], env.pose.copy()))
            labels.append(int(follower.next_action(env.pose)))
        actions.append(a)
        obs, _, done, info = env.step(a)
    m = info["metrics"]
    traj = np.asarray(env.trajectory)
    rec = None
    if record:
        rec = Episode.from_arrays(
            f"{record_prefix}-{ep.episode_id}", ep.scene_id, np.stack([f[0] for f in frames]),
            np.stack([f[1] for f in frames]), np.stack([f[2] for f in frames]), np.asarray(labels),
            goal={"type": "pointnav", "position": [round(float(v), 4) for v in ep.goal_position]},
            success=bool(m["success"]),
            info={"demonstrator": "shortest-path labels on policy rollouts (DAgger)",
                  "nav_episode_id": ep.episode_id, "executed_actions": [int(x) for x in actions],
                  "start_pose": [round(float(v), 5) for v in ep.start_pose],
                  "geodesic_distance": round(float(ep.geodesic_distance), 4),
                  "metrics": {k: (round(v, 5) if isinstance(v, float) else v) for k, v in m.items()},
                  "privileged_semantics": True})
    result = {
        "episode_id": ep.episode_id, "scene_id": ep.scene_id,
        "geodesic_distance": float(ep.geodesic_distance), "euclidean_distance": float(ep.euclidean_distance),
        "start_bearing_deg": start_bearing_deg(ep), **m, "outcome": classify(m, traj, max_steps),
        "actions": actions, "trajectory": traj, "start_pose": list(ep.start_pose),
        "goal_position": list(ep.goal_position),
    }
    return result, rec


def _make_env(size: int, max_steps: int, record: bool, noise=None):
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.noise import NoiseOptions

    return NavEnv(width=size, height=size, max_steps=max_steps, outputs=("rgb", "depth") if record else ("depth",),
                  noise=NoiseOptions.from_json(noise))


_PW: dict = {}  # a worker process's runner and env


def _worker_init(ckpt: str, device: str, size: int, max_steps: int, record: bool, prefix: str, noise=None,
                 noise_seed: int = 0) -> None:
    import os

    os.environ.setdefault("LP_NUM_THREADS", "0")
    import torch

    from imaginenav_train.pointnav import PointNavRunner

    torch.set_num_threads(1)
    _PW.update(runner=PointNavRunner.from_checkpoint(ckpt, device=device),
               env=_make_env(size, max_steps, record, noise), max_steps=max_steps, record=record, prefix=prefix,
               noise_seed=noise_seed)


def _worker_play(ep):
    return play_episode(_PW["env"], _PW["runner"], ep, max_steps=_PW["max_steps"], record=_PW["record"],
                        record_prefix=_PW["prefix"], noise_seed=_PW["noise_seed"])


def run_episodes(runner, episodes, *, max_steps: int = 500, size: int = 128, progress: bool = True,
                 record=None, workers: int = 1, ckpt=None, device: str = "cpu",
                 record_prefix: str = "dagger", noise: dict | None = None, noise_seed: int = 0) -> list[dict]:
    """Play the policy (a :class:`~imaginenav_train.pointnav.PointNavRunner`) on each episode, in order.

    ``record`` (a trajectory writer): also write every visited state with the shortest-path
    expert's action there as the label and the policy's action as the executed one (DAgger data), each
    recorded episode named ``record_prefix-<episode id>``.
    ``workers > 1`` (needs ``ckpt``, which each worker process loads): episodes are played in that many
    processes, one torch thread each; results and recorded episodes come back, and are written, in the
    episodes' order, the same as with one process (each episode resets the policy and the simulator).
    ``noise``: the simulator's noise (``NoiseOptions.to_json()``; None: none), seeded per episode from
    ``noise_seed`` and the episode's ids."""
    from tqdm import tqdm

    results = []
    bar = tqdm(total=len(episodes), desc="eval pointnav", unit="ep", disable=not progress)
    ok = 0
    t0 = time.perf_counter()
    steps_total = 0

    def done(res, rec):
        nonlocal ok, steps_total
        if record is not None:
            record.write(rec)
        ok += int(res["outcome"] == "success")
        steps_total += int(res["steps"])
        results.append(res)
        bar.update(1)
        bar.set_postfix(SR=f"{ok / len(results):.2f}", steps_per_s=f"{steps_total / (time.perf_counter() - t0):.0f}")

    try:
        if workers > 1 and len(episodes) > 1:
            import multiprocessing as mp

            if ckpt is None:
                raise ValueError("run_episodes: workers > 1 needs the checkpoint path each worker loads")
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(episodes)), initializer=_worker_init,
                          initargs=(str(ckpt), device, size, max_steps, record is not None, record_prefix,
                                    noise, noise_seed)) as pool:
                for res, rec in pool.imap(_worker_play, episodes, chunksize=1):
                    done(res, rec)
        else:
            env = _make_env(size, max_steps, record is not None, noise)
            try:
                for ep in episodes:
                    done(*play_episode(env, runner, ep, max_steps=max_steps, record=record is not None,
                                       record_prefix=record_prefix, noise_seed=noise_seed))
            finally:
                env.close()
    finally:
        bar.close()
    return results


def summarise(results: list[dict], seed: int = 0) -> dict:
    from imaginenav_eval.sim.metrics import aggregate

    agg = aggregate(results, seed=seed)
    out = {"aggregate": agg}
    counts = {k: 0 for k in ("success", *FAILURE_KINDS)}
    for r in results:
        counts[r["outcome"]] += 1
    n = max(len(results), 1)
    out["outcomes"] = {k: {"episodes": v, "fraction": v / n} for k, v in counts.items()}
    out["collisions"] = {
        "episodes_with_any": int(sum(r["collisions"] > 0 for r in results)),
        "mean_per_episode": float(np.mean([r["collisions"] for r in results])) if results else 0.0,
    }

    def by(key, bins):
        d = {}
        for name, lo, hi in bins:
            sel = [r for r in results if lo <= r[key] < hi]
            d[name] = {"episodes": len(sel),
                       "success": float(np.mean([r["success"] for r in sel])) if sel else None,
                       "spl": float(np.mean([r["spl"] for r in sel])) if sel else None}
        return d

    out["by_start_bearing"] = by("start_bearing_deg", BEARING_BINS)
    out["by_geodesic_distance"] = by("geodesic_distance", DISTANCE_BINS)
    for r in results:
        if "detour_ratio" not in r and "euclidean_distance" in r:
            r["detour_ratio"] = r["geodesic_distance"] / max(r["euclidean_distance"], 1e-6)
    if all("detour_ratio" in r for r in results):
        out["by_detour_ratio"] = by("detour_ratio", DETOUR_BINS)
    behind = [r for r in results if r["start_bearing_deg"] > 120]
    first_turn = [r for r in behind if r["actions"] and r["actions"][0] in (2, 3)]
    out["goal_behind"] = {"episodes": len(behind), "first_action_is_a_turn": len(first_turn),
                          "success": float(np.mean([r["success"] for r in behind])) if behind else None}
    return out


def trajectory_map(path, results: list[dict], max_panels: int = 6) -> int:
    """Top-down maps of the given episodes (path, start, goal circle, final pose); returns the count drawn."""
    import cv2

    from imaginenav_eval.sim.house_generator import house_for_scene
    from imaginenav_eval.sim.topdown import panel_grid, trajectory_panel

    pick = results[:max_panels]
    if not pick:
        return 0
    panels = []
    for r in pick:
        house = house_for_scene(r["scene_id"])
        title = (f"{r['episode_id']}: {r['outcome'].upper()}, {r['steps']} steps, {r['collisions']} coll, "
                 f"d={r['distance_to_goal']:.2f} m, geo {r['geodesic_distance']:.1f} m")
        panels.append(trajectory_panel(house, r["trajectory"], title, goal_point=r["goal_position"]))
    cv2.imwrite(str(path), panel_grid(panels)[..., ::-1])
    return len(pick)


def failure_map(path, results: list[dict], max_panels: int = 6) -> int:
    """Maps of the first few failures (of the first episodes when nothing failed)."""
    fails = [r for r in results if r["outcome"] != "success"]
    return trajectory_map(path, fails or results, max_panels)


def write_results(out_dir: Path, results: list[dict], summary: dict) -> list[str]:
    """episodes.csv (one row per episode) and failures.png in ``out_dir``; returns the file names."""
    import csv

    cols = ["episode_id", "scene_id", "outcome", "success", "spl", "soft_spl", "distance_to_goal", "steps",
            "collisions", "path_length", "shortest_path_length", "geodesic_distance", "euclidean_distance",
            "start_bearing_deg"]
    with open(out_dir / "episodes.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in results:
            w.writerow([f"{r.get(c, float('nan')):.6g}" if isinstance(r.get(c, 0.0), float) else r[c] for c in cols])
    files = ["episodes.csv"]
    if failure_map(out_dir / "failures.png", results):
        files.append("failures.png")
    return files


def headline(summary: dict) -> str:
    a = summary["aggregate"]
    if a.get("episodes", 0) == 0:
        return "no episodes"
    sr, spl = a["success"], a["spl"]
    o = summary["outcomes"]
    fails = ", ".join(f"{k} {o[k]['episodes']}" for k in FAILURE_KINDS)
    return (f"{a['episodes']} episodes: SR {sr['mean']:.1%} [{sr['ci_low']:.1%}, {sr['ci_high']:.1%}], "
            f"SPL {spl['mean']:.3f} [{spl['ci_low']:.3f}, {spl['ci_high']:.3f}]; failures: {fails}")


def evaluate_pointnav(ckpt, out, *, split: str | None = "grid-val", episodes_file=None, per_scene: int = 10,
                      limit: int | None = None, max_steps: int = 500, size: int = 128, seed: int = 0,
                      device: str = "cpu", overwrite: bool = False, progress: bool = True, seeds=None,
                      dagger_out=None, workers: int = 1, noise=None) -> dict:
    """Evaluate a PointNav checkpoint; writes ``out/`` (summary.json = card, episodes.csv, failures.png).

    ``dagger_out``: also record the rollouts (in grid-train houses only) with the expert's labels as a
    trajectory dataset for the next round of training. ``noise``: the simulator's
    :class:`~imaginenav_eval.sim.noise.NoiseOptions` (None: none), seeded per episode from ``seed``."""
    import contextlib

    from imaginenav_data.cards import atomic_output_dir, check_output_not_input, make_card, write_json
    from imaginenav_data.trajectories import open_trajectory_writer
    from imaginenav_train.checkpoints import read_checkpoint_meta
    from imaginenav_train.pointnav import PointNavRunner

    if max_steps < 1:
        raise UserError(f"--max-steps {max_steps}: must be at least 1")
    if not 16 <= size <= 1024:
        raise UserError(f"--size {size}: choose 16..1024 pixels")
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
    check_output_not_input(out, [episodes_file, dagger_out])
    if dagger_out is not None:
        if episodes_file is not None:
            raise UserError("--dagger-out samples grid-train episodes; it excludes --episodes-file")
        check_output_not_input(dagger_out, [out, ckpt], option="--dagger-out")
        if Path(dagger_out).exists() and not overwrite:
            raise UserError(f"{dagger_out}: output already exists (pass --overwrite to replace it)")
    noise_json = None if noise is None or noise.is_none else noise.to_json()
    weights, meta = read_checkpoint_meta(ckpt, kind="pointnav")
    runner = PointNavRunner.from_checkpoint(ckpt, device=device)
    episodes, source = pointnav_episodes(split if episodes_file is None else None, episodes_file, per_scene, limit,
                                         progress=progress, seeds=seeds, allow_train=dagger_out is not None)
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        writer = None
        if dagger_out is not None:
            from imaginenav_eval.sim import CAMERA_HEIGHT, DEPTH_RANGE, HFOV_DEG

            writer = stack.enter_context(open_trajectory_writer(dagger_out, meta={
                "source": "imaginenav eval pointnav --dagger-out", "demonstrator": "shortest-path labels (DAgger)",
                "policy_checkpoint": str(weights), "policy_sha256": meta["weights"]["sha256"],
                "privileged_semantics": True, "episodes_from": source, "max_steps": max_steps,
                **({"noise": noise_json} if noise_json else {}),
                "camera": {"hfov_deg": HFOV_DEG, "height_m": CAMERA_HEIGHT, "pitch_deg": 0.0,
                           "depth_range_m": list(DEPTH_RANGE), "depth": "z-depth, clipped"}}, overwrite=overwrite))
        # recorded episodes are named after the policy that drove them, so the rounds of DAgger on the same houses
        # can be trained on together (the trainer refuses an episode id that two inputs share)
        results = run_episodes(runner, episodes, max_steps=max_steps, size=size, progress=progress, record=writer,
                               workers=workers, ckpt=weights, device=device,
                               record_prefix=f"dagger-{meta['weights']['sha256'][:8]}", noise=noise_json,
                               noise_seed=seed)
    secs = time.perf_counter() - t0
    summary = summarise(results, seed=seed)
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        files = write_results(tmp, results, summary)
        card = make_card(
            "pointnav-eval",
            config={"ckpt": str(ckpt), "max_steps": max_steps, "size": size, "bootstrap_seed": seed,
                    "workers": workers, "noise": noise_json or "none",
                    "success_distance_m": 0.2, "dagger_out": str(dagger_out) if dagger_out else None, **source},
            checkpoint={"weights": str(weights), "sha256": meta["weights"]["sha256"],
                        "trained_on": (meta["config"].get("data") or {}).get("path")},
            sensors=SENSORS_NOTE if noise_json is None else f"depth + GPS+compass (simulator noise: {noise.label()})",
            privileged=None,
            episodes=len(results),
            seconds=round(secs, 2),
            steps_per_s=float(sum(r["steps"] for r in results) / max(secs, 1e-9)),
            headline=headline(summary),
            files=["summary.json", *files],
            **summary,
        )
        write_json(tmp / "summary.json", card)
    return card
