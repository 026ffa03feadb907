"""``imaginenav collect-demos``: run a demonstrator over a split's houses and record trajectories.

Work is split into (house seed, episode index) units; each unit is seeded on its own, so the
output does not depend on the number of workers (``-j``). Workers render and act; the parent
process writes episodes in order through :func:`imaginenav_data.trajectories.open_trajectory_writer`.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from imaginenav_data.errors import UserError


@dataclasses.dataclass
class CollectConfig:
    demonstrator: str = "human-like"
    task: str = "objectnav"
    episodes: int = 100
    episodes_per_house: int = 10
    size: int = 128
    seed: int = 0
    noise: float = 0.0
    only_successful: bool = False
    max_steps: int = 500


_WORKER: dict = {}


def _worker_init(cfg: CollectConfig, given=None):
    import os

    os.environ.setdefault("LP_NUM_THREADS", "0")
    from imaginenav_eval.demonstrators import make_demonstrator
    from imaginenav_eval.sim.env import NavEnv

    _WORKER["cfg"] = cfg
    _WORKER["env"] = NavEnv(width=cfg.size, height=cfg.size, max_steps=cfg.max_steps)
    _WORKER["demo"] = make_demonstrator(cfg.demonstrator, noise=cfg.noise, seed=cfg.seed)
    _WORKER["episodes"] = {}
    _WORKER["given"] = given  # {house seed: [NavEpisode]} from --episodes-file, or None


def _house_episodes(seed: int):
    from imaginenav_eval.sim.episodes import generate_episodes

    if _WORKER.get("given") is not None:
        return _WORKER["given"].get(seed, [])
    cache = _WORKER["episodes"]
    if seed not in cache:
        cfg = _WORKER["cfg"]
        env = _WORKER["env"]
        house = env.load_house(seed)
        cache.clear()
        cache[seed] = generate_episodes(house, cfg.episodes_per_house, seed=cfg.seed, task=cfg.task)
    return cache[seed]


def _run_unit(unit):
    """Play one episode; returns an imaginenav_data Episode (or None if the house has fewer)."""
    from imaginenav_data.schema import Episode

    house_seed, k = unit
    cfg = _WORKER["cfg"]
    eps = _house_episodes(house_seed)
    if k >= len(eps):
        return None
    ep = eps[k]
    rng = np.random.default_rng([cfg.seed, house_seed, k, 0xDE30])
    t0 = time.perf_counter()
    res = _WORKER["demo"].run(_WORKER["env"], ep, rng)
    frames = res["frames"]
    goal = {"type": ep.task}
    if ep.task == "pointnav":
        goal["position"] = [round(float(v), 4) for v in ep.goal_position]
    else:
        goal["category"] = ep.object_category
        goal["object_ids"] = list(ep.goal_object_ids)
        if ep.task == "insinav":
            goal["instance_id"] = ep.goal_object_id
    info = {
        "demonstrator": cfg.demonstrator,
        "nav_episode_id": ep.episode_id,
        "start_pose": [round(float(v), 5) for v in ep.start_pose],
        "geodesic_distance": round(ep.geodesic_distance, 4),
        "metrics": {k2: (round(v, 5) if isinstance(v, float) else v) for k2, v in res["metrics"].items()},
        "privileged_semantics": True,
    }
    if cfg.noise > 0:
        info["action_noise"] = cfg.noise
        info["executed_actions"] = [int(a) for a in res["executed"]]
    episode = Episode.from_arrays(
        episode_id=f"{ep.episode_id}",
        scene_id=ep.scene_id,
        rgb=np.stack([f["rgb"] for f in frames]),
        depth=np.stack([f["depth"] for f in frames]),
        pose=np.stack([f["pose"] for f in frames]),
        action=np.asarray(res["labels"], np.int64),
        goal=goal,
        success=bool(res["metrics"]["success"]),
        info=info,
    )
    return episode, time.perf_counter() - t0


def _save_previews(path, previews):
    """Top-down maps of the first recorded episodes (a picture of what the demonstrator does)."""
    import cv2

    from imaginenav_eval.sim.house import generate_house, seed_from_scene_id
    from imaginenav_eval.sim.topdown import panel_grid, trajectory_panel

    if not previews:
        return
    panels = []
    for scene_id, poses, goal, success, spl, eid in previews:
        house = generate_house(seed_from_scene_id(scene_id))
        what = goal.get("category") or "point"
        title = f"{eid}: {what}, {'success' if success else 'FAIL'}, SPL {spl:.2f}, {len(poses)} steps"
        panels.append(trajectory_panel(house, poses, title, goal_ids=goal.get("object_ids", [])))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), panel_grid(panels)[..., ::-1])


def _add_timing_to_card(out, summary):
    import json
    from pathlib import Path

    from imaginenav_data.cards import write_json

    card_path = Path(out) / "card.json"
    card = json.loads(card_path.read_text())
    card["timing"] = {k: summary[k] for k in ("seconds", "frames_per_s", "workers")}
    write_json(card_path, card)


def plan_units(house_seeds, cfg: CollectConfig):
    """(house, episode index) units: houses in split order, ``episodes_per_house`` each."""
    units = []
    for s in house_seeds:
        for k in range(cfg.episodes_per_house):
            units.append((int(s), k))
    return units


def collect_demos(out, house_seeds, cfg: CollectConfig, fmt: str = "parquet", workers: int = 1,
                  overwrite: bool = False, video: bool = False, progress: bool = True, split: str | None = None,
                  episodes_file=None) -> dict:
    """Record ``cfg.episodes`` demonstrations; with ``episodes_file`` play that file's episodes
    (in file order) instead of sampling new ones in ``house_seeds``."""
    from tqdm import tqdm

    from imaginenav_data.trajectories import open_trajectory_writer
    from imaginenav_eval.demonstrators import DEMONSTRATORS
    from imaginenav_eval.sim import GENERATOR_VERSION

    if cfg.demonstrator not in DEMONSTRATORS:
        raise UserError(f"--demonstrator {cfg.demonstrator!r}: choose one of {', '.join(DEMONSTRATORS)}")
    if cfg.task not in ("objectnav", "insinav", "pointnav", "from-file"):
        raise UserError(f"--task {cfg.task!r}: choose objectnav, insinav or pointnav")
    if cfg.task == "pointnav" and cfg.demonstrator == "human-like":
        raise UserError("--task pointnav needs --demonstrator shortest-path (the human-like one searches for objects)")
    if cfg.noise and cfg.demonstrator != "shortest-path":
        raise UserError("--noise applies to --demonstrator shortest-path only")
    if cfg.episodes <= 0:
        raise UserError(f"--episodes {cfg.episodes}: must be positive")
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    given = None
    if episodes_file is not None:
        from imaginenav_eval.sim.episodes import check_episode_in_house, load_episodes
        from imaginenav_eval.sim.house import generate_house

        eps = load_episodes(episodes_file)
        if not eps:
            raise UserError(f"{episodes_file}: the file holds no episodes")
        given = {}
        for e in eps:
            if cfg.demonstrator == "human-like" and e.task == "pointnav":
                raise UserError(f"{episodes_file}: episode {e.episode_id}: pointnav episodes need --demonstrator shortest-path")
            given.setdefault(e.seed, []).append(e)
        for s_, lst in given.items():
            h = generate_house(s_)
            for e in lst:
                check_episode_in_house(e, h, where=f"{episodes_file}: ")
        house_seeds = list(given)
        units = [(s_, k) for s_ in given for k in range(len(given[s_]))]
        cfg = dataclasses.replace(cfg, episodes=min(cfg.episodes, len(units)), task="from-file")
    else:
        units = plan_units(house_seeds, cfg)
    meta = {
        "source": "imaginenav collect-demos",
        "demonstrator": cfg.demonstrator,
        "privileged_semantics": True,
        "config": dataclasses.asdict(cfg),
        "split": split,
        "episodes_file": str(episodes_file) if episodes_file is not None else None,
        "generator_version": GENERATOR_VERSION,
        "house_seed_pool": [int(min(house_seeds)), int(max(house_seeds))] if len(house_seeds) else [],
        "camera": {"hfov_deg": 79.0, "height_m": 0.88, "depth_range_m": [0.5, 5.0], "depth": "z-depth, clipped"},
    }
    previews: list = []
    stats = {"episodes": 0, "frames": 0, "successes": 0, "skipped_unsuccessful": 0, "spl": [], "houses": set()}
    t_start = time.perf_counter()
    pool = None
    try:
        if workers == 1:
            _worker_init(cfg, given)
            results = map(_run_unit, units)
        else:
            import multiprocessing as mp

            pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(cfg, given))
            results = pool.imap(_run_unit, units, chunksize=1)
        with open_trajectory_writer(out, format=fmt, fps=10, video=video, meta=meta, overwrite=overwrite) as writer:
            bar = tqdm(total=cfg.episodes, desc=f"collect-demos ({cfg.demonstrator})", unit="ep", disable=not progress)
            for r in results:
                if r is None:
                    continue
                episode, _dt = r
                if cfg.only_successful and not episode.success:
                    stats["skipped_unsuccessful"] += 1
                    continue
                writer.write(episode)
                if len(previews) < 6:
                    previews.append((episode.scene_id, episode.pose.copy(), episode.goal, episode.success,
                                     episode.info["metrics"]["spl"], episode.episode_id))
                stats["episodes"] += 1
                stats["frames"] += episode.num_frames
                stats["successes"] += int(episode.success)
                stats["spl"].append(episode.info["metrics"]["spl"])
                stats["houses"].add(episode.scene_id)
                el = time.perf_counter() - t_start
                bar.update(1)
                bar.set_postfix(frames_per_s=f"{stats['frames'] / max(el, 1e-9):.0f}",
                                success=f"{stats['successes'] / stats['episodes']:.2f}")
                if stats["episodes"] >= cfg.episodes:
                    break
            bar.close()
            if stats["episodes"] < cfg.episodes:
                raise UserError(f"only {stats['episodes']} of {cfg.episodes} episodes could be made from "
                                f"{len(house_seeds)} houses; give more houses (--seeds) or fewer --episodes")
            summary = {
                "episodes": stats["episodes"],
                "frames": stats["frames"],
                "houses": len(stats["houses"]),
                "success_rate": stats["successes"] / stats["episodes"],
                "spl_mean": round(float(np.mean(stats["spl"])), 6),
                "skipped_unsuccessful": stats["skipped_unsuccessful"],
            }
            # deterministic numbers only: this meta also goes into the data file's footer
            writer.meta["collection"] = dict(summary)
            _save_previews(writer.path / "trajectories.png", previews)
        elapsed = time.perf_counter() - t_start
        summary.update({"seconds": round(elapsed, 2), "frames_per_s": stats["frames"] / elapsed, "workers": workers})
        _add_timing_to_card(out, summary)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        env = _WORKER.get("env")
        if env is not None:
            env.close()
            _WORKER.clear()
    return summary


def bench_collect(episodes: int = 30, size: int = 128, demonstrator: str = "human-like", fmt: str = "parquet",
                  core: int | None = None, keep=None) -> dict:
    """End-to-end collect-demos speed on one core (render + demonstrator + write), in frames/s."""
    import os
    import shutil
    import tempfile
    from pathlib import Path

    from imaginenav_eval.sim.bench import pin_to_one_core
    from imaginenav_eval.splits import load_split

    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    tmp = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="imaginenav-bench-"))
    try:
        core_used = pin_to_one_core(core)
        cfg = CollectConfig(demonstrator=demonstrator, task="pointnav" if demonstrator == "shortest-path" else "objectnav",
                            episodes=episodes, episodes_per_house=10, size=size)
        seeds = load_split("grid-train").seeds
        # warm-up outside the timing: imports, first context
        collect_demos(tmp / "warmup", seeds[:1], dataclasses.replace(cfg, episodes=1, episodes_per_house=1),
                      fmt=fmt, progress=False, overwrite=True)
        t0 = time.process_time()
        s = collect_demos(tmp / "demos", seeds, cfg, fmt=fmt, progress=False, overwrite=True)
        cpu = time.process_time() - t0
        return {
            "frames_per_s": s["frames_per_s"],
            "frames_per_cpu_s": s["frames"] / cpu,
            "episodes": s["episodes"],
            "frames": s["frames"],
            "success_rate": s["success_rate"],
            "demonstrator": demonstrator,
            "format": fmt,
            "resolution": f"{size}x{size}",
            "core": core_used,
            "threads": 1,
        }
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
