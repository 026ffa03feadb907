"""``imaginenav collect-demos``: run a demonstrator over houses and record trajectories.

Work is split into units of one house's episodes — (house seed, episode indices) when episodes
are sampled, indices of consecutive episodes of one house when they come from a file — and each
episode is seeded on its own, so the output does not depend on the number of workers (``-j``) or
on how episodes are grouped into units. With several workers a unit holds up to ``HOUSE_CHUNK``
episodes, so a house is generated and its episodes sampled by one worker instead of by every
worker that plays one of them (with one worker, one episode per unit: it keeps the house).
Workers render and act; the parent process writes episodes in order through
:func:`imaginenav_data.trajectories.open_trajectory_writer`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.sim import CAMERA_HEIGHT, DEPTH_RANGE, HFOV_DEG

TASKS = ("objectnav", "insinav", "pointnav")
HOUSE_CHUNK = 4  # episodes of one house per work unit when -j > 1 (memory: a unit's episodes are held at once)


@dataclasses.dataclass
class CollectOptions:
    demonstrator: str = "human-like"
    task: str = "objectnav"  # for sampled episodes
    episodes: int = 100
    episodes_per_house: int = 10
    episode_seed: int = 0  # seed of the episode sampler (a split's episode_seed by default)
    seed: int = 0  # seed of the demonstrator's own randomness
    size: int = 128
    noise: float = 0.0
    only_successful: bool = False
    max_steps: int = 500
    preset: str = "standard"  # the house preset of sampled episodes' houses (a split's)
    # the simulator's noise (NoiseOptions.to_json(), collect-demos --sim-noise ...; None: none): not the
    # demonstrator's action noise above. Left out of the recorded config when None.
    sim_noise: dict | None = None

    def noise_options(self):
        from imaginenav_eval.sim.noise import NoiseOptions

        return NoiseOptions.from_json(self.sim_noise)

    def validate(self) -> None:
        from imaginenav_eval.demonstrators import DEMONSTRATORS

        if self.demonstrator not in DEMONSTRATORS:
            raise UserError(f"--demonstrator {self.demonstrator!r}: choose one of {', '.join(DEMONSTRATORS)}")
        if self.task not in TASKS:
            raise UserError(f"--task {self.task!r}: choose objectnav, insinav or pointnav")
        if self.task == "pointnav" and self.demonstrator == "human-like":
            raise UserError("--task pointnav needs --demonstrator shortest-path "
                            "(the human-like one searches for objects)")
        if not 0.0 <= self.noise < 1.0:
            raise UserError(f"--noise {self.noise}: must be a probability in [0, 1)")
        if self.noise and self.demonstrator != "shortest-path":
            raise UserError("--noise applies to --demonstrator shortest-path only")
        if self.episodes <= 0:
            raise UserError(f"--episodes {self.episodes}: must be positive")
        if self.episodes_per_house <= 0:
            raise UserError(f"--episodes-per-house {self.episodes_per_house}: must be positive")
        if self.max_steps < 2:
            raise UserError(f"--max-steps {self.max_steps}: must be at least 2")
        if not 16 <= self.size <= 1024:
            raise UserError(f"--size {self.size}: choose 16..1024 pixels")
        if self.seed < 0 or self.episode_seed < 0:
            raise UserError(f"--seed {self.seed} / --episode-seed {self.episode_seed}: seeds are non-negative integers")
        from imaginenav_eval.sim import check_preset

        try:
            check_preset(self.preset)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        noise = self.noise_options()
        noise.validate()
        if noise.odometry != "true":
            raise UserError(f"--odometry {noise.odometry}: the demonstrators drive by the simulator's shortest paths "
                            "from the true pose, which the demonstrations record; use --odometry true")

    def to_json(self) -> dict:
        """The options as the card records them (``preset`` only when not standard and ``sim_noise`` only when
        set, so standard noise-free cards keep their bytes)."""
        d = dataclasses.asdict(self)
        if d["preset"] == "standard":
            del d["preset"]
        if not d["sim_noise"]:
            d.pop("sim_noise")
        return d


# ------------------------------------------------------------------ worker side

_WORKER: dict = {}


def _worker_init(cfg: CollectOptions, given=None, pre_encode: bool = False):
    import os

    os.environ.setdefault("LP_NUM_THREADS", "0")
    from imaginenav_eval.demonstrators import make_demonstrator
    from imaginenav_eval.sim.env import NavEnv

    env = NavEnv(width=cfg.size, height=cfg.size, max_steps=cfg.max_steps, noise=cfg.noise_options())
    env.noise_seed = cfg.seed  # the simulator's noise (if any): seeded from --seed and each episode's ids
    _WORKER.update(cfg=cfg, given=given, sampled={}, pre_encode=pre_encode, env=env,
                   demo=make_demonstrator(cfg.demonstrator, noise=cfg.noise))


def work_units(house_seeds, episodes_per_house: int, workers: int) -> list[tuple]:
    """``("sample", house seed, episode indices)`` in house order: one episode per unit with one
    worker (it keeps the house between units), up to ``HOUSE_CHUNK`` of a house with several."""
    size = 1 if workers <= 1 else max(1, min(episodes_per_house, HOUSE_CHUNK))
    return [("sample", int(s), tuple(range(k, min(k + size, episodes_per_house))))
            for s in house_seeds for k in range(0, episodes_per_house, size)]


def given_units(given, workers: int) -> list[tuple]:
    """``("given", indices)`` in file order: runs of consecutive episodes of one house, up to
    ``HOUSE_CHUNK`` each with several workers (one episode each with one worker)."""
    units: list[tuple] = []
    size = 1 if workers <= 1 else HOUSE_CHUNK
    for i, e in enumerate(given):
        last = units[-1][1] if units else None
        if last and len(last) < size and given[last[-1]].scene_id == e.scene_id:
            units[-1] = ("given", last + (i,))
        else:
            units.append(("given", (i,)))
    return units


def demo_seed(seed: int, house_seed: int, k: int) -> list[int]:
    """The seed list of the demonstrator's rng for episode ``k`` sampled in a house (collect-demos')."""
    return [seed, house_seed, k, 0xDE30]


def house_episodes(cache: dict, env, house_seed: int, preset: str, n: int, episode_seed: int, task: str) -> list:
    """The ``n`` episodes sampled in a house, loading it into ``env`` the first time it is asked for (``cache``
    keeps the current house's only: a worker's units come house by house)."""
    if house_seed not in cache:
        from imaginenav_eval.sim.episodes import generate_episodes
        from imaginenav_eval.sim.house import scene_id_for_seed

        cache.clear()
        house = env.load_house(scene_id_for_seed(house_seed, preset))
        cache[house_seed] = generate_episodes(house, n, seed=episode_seed, task=task)
    return cache[house_seed]


def _episodes_for(unit):
    """(NavEpisode, seed list of its demonstrator rng) of each episode of a unit (None: no such
    episode)."""
    cfg = _WORKER["cfg"]
    if unit[0] == "given":
        return [(_WORKER["given"][i], [cfg.seed, i, 0xF11E]) for i in unit[1]]
    _, house_seed, ks = unit
    eps = house_episodes(_WORKER["sampled"], _WORKER["env"], house_seed, cfg.preset, cfg.episodes_per_house,
                         cfg.episode_seed, cfg.task)
    return [((eps[k] if k < len(eps) else None), demo_seed(cfg.seed, house_seed, k)) for k in ks]


def _run_unit(unit) -> list:
    """Play a unit's episodes; returns a list of imaginenav_data Episodes (None where the house
    has fewer)."""
    return [None if ep is None else _play(ep, rng_seed) for ep, rng_seed in _episodes_for(unit)]


def _play(ep, rng_seed):
    """Play one episode; returns an imaginenav_data Episode."""
    from imaginenav_data.schema import Episode

    cfg = _WORKER["cfg"]
    res = _WORKER["demo"].run(_WORKER["env"], ep, np.random.default_rng(rng_seed))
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
        "metrics": {k: (round(v, 5) if isinstance(v, float) else v) for k, v in res["metrics"].items()},
        "privileged_semantics": True,
    }
    if cfg.sim_noise:
        info["sim_noise"] = cfg.noise_options().label()
    if cfg.noise > 0:
        info["action_noise"] = cfg.noise
        info["executed_actions"] = [int(a) for a in res["executed"]]
    episode = Episode.from_arrays(
        episode_id=ep.episode_id,
        scene_id=ep.scene_id,
        rgb=np.stack([f["rgb"] for f in frames]),
        depth=np.stack([f["depth"] for f in frames]),
        pose=np.stack([f["pose"] for f in frames]),
        action=np.asarray(res["labels"], np.int64),
        goal=goal,
        success=bool(res["metrics"]["success"]),
        info=info,
    )
    if _WORKER["pre_encode"]:
        from imaginenav_data.encoding import pre_encode

        pre_encode(episode)  # PNG work in the worker, not in the writing parent
    return episode


# ------------------------------------------------------------------ parent side


def load_given_episodes(path, demonstrator: str):
    """Episodes of an episode file, checked against their regenerated houses."""
    from imaginenav_eval.sim.episodes import check_episode_in_house, load_episodes
    from imaginenav_eval.sim.house_generator import house_for_scene

    eps = load_episodes(path)
    if not eps:
        raise UserError(f"{path}: the file holds no episodes")
    houses = {}
    for e in eps:
        if demonstrator == "human-like" and e.task == "pointnav":
            raise UserError(f"{path}: episode {e.episode_id}: pointnav episodes need --demonstrator shortest-path")
        if e.scene_id not in houses:
            houses[e.scene_id] = house_for_scene(e.scene_id)
        check_episode_in_house(e, houses[e.scene_id], where=f"{path}: ")
    return eps


def _save_previews(path, previews):
    """Top-down maps of the first recorded episodes (a picture of what the demonstrator does)."""
    import cv2

    from imaginenav_eval.sim.house_generator import house_for_scene
    from imaginenav_eval.sim.topdown import panel_grid, trajectory_panel

    if not previews:
        return
    panels = []
    for scene_id, poses, goal, success, spl, eid in previews:
        house = house_for_scene(scene_id)
        what = goal.get("category") or "point"
        title = f"{eid}: {what}, {'success' if success else 'FAIL'}, SPL {spl:.2f}, {len(poses)} steps"
        ids = [goal["instance_id"]] if goal.get("type") == "insinav" else goal.get("object_ids", [])
        panels.append(trajectory_panel(house, poses, title, goal_ids=ids, goal_point=goal.get("position")))
    cv2.imwrite(str(path), panel_grid(panels)[..., ::-1])


def collect_demos(out, cfg: CollectOptions, house_seeds=None, given=None, fmt: str = "parquet", workers: int = 1,
                  overwrite: bool = False, video: bool = False, progress: bool = True,
                  source: dict | None = None) -> dict:
    """Record ``cfg.episodes`` demonstrations.

    Episodes are sampled ``cfg.episodes_per_house`` per house from ``house_seeds`` (in order), or,
    with ``given`` (a list of NavEpisode, e.g. from :func:`load_given_episodes`), played in list
    order. ``source`` (JSON-able) says where they came from, for the card.
    """
    from tqdm import tqdm

    from imaginenav_data.parallel import ordered_map
    from imaginenav_data.trajectories import open_trajectory_writer
    from imaginenav_eval.sim import generator_version
    from imaginenav_eval.sim.episodes import episodes_generator_version

    cfg.validate()
    if fmt not in ("parquet", "lerobot"):
        raise UserError(f"--format {fmt!r}: choose parquet or lerobot")
    if video and fmt != "lerobot":
        raise UserError("--video needs --format lerobot (parquet stores lossless PNG frames)")
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    if given is not None:
        if cfg.episodes > len(given):
            raise UserError(f"--episodes {cfg.episodes}: the episode file holds only {len(given)}")
        units = given_units(given, workers)
    else:
        units = work_units(house_seeds, cfg.episodes_per_house, workers)
    per_unit = max((len(u[-1]) for u in units), default=1)
    meta = {
        "source": "imaginenav collect-demos",
        "demonstrator": cfg.demonstrator,
        "privileged_semantics": True,
        "config": cfg.to_json(),
        "episodes_from": source or {},
        "generator_version": (episodes_generator_version(given) if given is not None
                              else generator_version(cfg.preset)),
        "camera": {"hfov_deg": HFOV_DEG, "height_m": CAMERA_HEIGHT, "pitch_deg": 0.0,
                   "depth_range_m": list(DEPTH_RANGE), "depth": "z-depth, clipped"},
    }
    if cfg.sim_noise:  # the frames are what the noisy camera saw; poses and metrics are the true ones
        meta["sim_noise"] = {"label": cfg.noise_options().label(), **cfg.sim_noise}
    stats = {"episodes": 0, "frames": 0, "successes": 0, "skipped_unsuccessful": 0, "spl": [], "houses": set()}
    previews: list = []
    t_start = time.perf_counter()
    try:
        # at most about 4 episodes per worker in flight, as with one episode per unit
        results = ordered_map(_run_unit, units, workers, window=max(workers + 1, 4 * workers // per_unit),
                              initializer=_worker_init, initargs=(cfg, given, fmt == "parquet" and workers > 1))
        with open_trajectory_writer(out, format=fmt, fps=10, video=video, meta=meta, overwrite=overwrite) as writer:
            bar = tqdm(total=cfg.episodes, desc=f"collect-demos ({cfg.demonstrator})", unit="ep", disable=not progress)
            for episode in (e for unit_episodes in results for e in unit_episodes):
                if episode is None:
                    continue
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
                bar.update(1)
                bar.set_postfix(frames_per_s=f"{stats['frames'] / max(time.perf_counter() - t_start, 1e-9):.0f}",
                                success=f"{stats['successes'] / stats['episodes']:.2f}")
                if stats["episodes"] >= cfg.episodes:
                    break
            bar.close()
            if stats["episodes"] < cfg.episodes:
                n_houses = len(house_seeds) if house_seeds is not None else len({e.scene_id for e in given})
                raise UserError(f"only {stats['episodes']} of {cfg.episodes} episodes could be made from "
                                f"{houses_text(n_houses)}; give more houses (--seeds) or fewer --episodes")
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
    finally:
        results.close()  # stops the workers when the loop ended early
        env = _WORKER.get("env")
        if env is not None:
            env.close()
        _WORKER.clear()
    elapsed = time.perf_counter() - t_start
    summary.update({"seconds": round(elapsed, 2), "frames_per_s": stats["frames"] / elapsed, "workers": workers})
    return summary


def houses_text(n: int) -> str:
    """``1 house`` / ``N houses``."""
    return f"{n} house" if n == 1 else f"{n:,} houses"


def summary_line(summary: dict, out) -> str:
    """The one-line summary of a collection (what ``collect-demos`` prints), with the right plurals
    and a note when every episode came from one house (then ``build-dataset`` has no val scene)."""
    n_ep, n_h = summary["episodes"], summary["houses"]
    line = (f"{n_ep} episode{'' if n_ep == 1 else 's'}, {summary['frames']} frames from {houses_text(n_h)}, "
            f"success {summary['success_rate']:.1%}, SPL {summary['spl_mean']:.3f}, "
            f"{summary['frames_per_s']:.0f} frames/s -> {out}")
    if n_h == 1 and n_ep > 1:
        line += ("\n  note: every episode is from one house, so a dataset built from it has no val split "
                 "(split by scene); collect from more houses (--seeds, fewer episodes per house)")
    return line


def bench_collect(episodes: int = 30, size: int = 128, demonstrator: str = "human-like", fmt: str = "parquet",
                  core: int | None = None, episodes_per_house: int = 2, noise: float = 0.0, workers: int = 1) -> dict:
    """collect-demos end to end (render + demonstrator + write), in frames/s, on one house and over many.

    Two runs of ``episodes`` episodes sampled the same way (so with the same per-frame work):
    ``episodes_per_house`` per house over grid-train houses (house generation, navigation grid,
    mesh and renderer set-up paid every ``episodes_per_house`` episodes), and all in one of those
    houses, the one of median navigable area (sampling an episode costs distance fields, whose
    price grows with the house), its set-up paid once. ``slowdown`` = one-house frames/s / many-house frames/s
    (1.0: per-house set-up costs nothing; ``slowdown_cpu`` the same per CPU second, steadier on a
    busy machine); ``setup_cpu_s_per_house`` is the CPU time a house costs beyond its frames.
    With ``workers`` = 1 both run in this process pinned to one core (``core``); with more they
    run ``-j workers`` on the cores this process may use, and the CPU times include the workers'.
    """
    import resource
    import shutil
    import tempfile
    from pathlib import Path

    from imaginenav_eval.evaluation.splits import load_split
    from imaginenav_eval.sim.bench import one_core

    cfg = CollectOptions(demonstrator=demonstrator, task="pointnav" if demonstrator == "shortest-path" else "objectnav",
                         episodes=episodes, episodes_per_house=episodes_per_house, size=size, noise=noise)
    cfg.validate()
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    if workers > 1 and core is not None:
        raise UserError("--core pins one process: use it with -j 1")

    def cpu_s() -> float:  # this process and its finished workers
        a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime

    tmp = Path(tempfile.mkdtemp(prefix="imaginenav-bench-"))
    try:
        with one_core(core) if workers == 1 else contextlib.nullcontext(None) as core_used:
            from imaginenav_eval.sim.house_generator import generate_house

            seeds = load_split("grid-train").seeds
            # warm-up outside the timing: imports, the first GL context
            collect_demos(tmp / "warmup", dataclasses.replace(cfg, episodes=1, episodes_per_house=1), seeds[-1:],
                          fmt=fmt, progress=False)
            used = seeds[:-(-episodes // episodes_per_house)]  # the houses the many-house run needs (or more)
            area = {s: int(generate_house(s).navgrid.navigable.sum()) for s in used}
            median = sorted(used, key=lambda s: (area[s], s))[len(used) // 2]
            runs = {}
            for name, per_house, houses in (("one_house", episodes, [median]), ("many_houses", episodes_per_house,
                                                                                  seeds)):
                c0 = cpu_s()
                s = collect_demos(tmp / name, dataclasses.replace(cfg, episodes_per_house=per_house), houses,
                                  fmt=fmt, workers=workers, progress=False)
                runs[name] = dict(s, cpu_s=cpu_s() - c0)
        one, many = runs["one_house"], runs["many_houses"]
        setup = (many["cpu_s"] / many["frames"] - one["cpu_s"] / one["frames"]) * many["frames"] / many["houses"]
        return {
            "frames_per_s": many["frames_per_s"],
            "frames_per_cpu_s": many["frames"] / many["cpu_s"],
            "one_house_frames_per_s": one["frames_per_s"],
            "one_house_frames_per_cpu_s": one["frames"] / one["cpu_s"],
            "slowdown": one["frames_per_s"] / many["frames_per_s"],
            "slowdown_cpu": (one["frames"] / one["cpu_s"]) / (many["frames"] / many["cpu_s"]),
            "setup_cpu_s_per_house": setup,
            "episodes": many["episodes"],
            "houses": many["houses"],
            "one_house_seed": median,
            "episodes_per_house": episodes_per_house,
            "frames": many["frames"],
            "one_house_frames": one["frames"],
            "success_rate": many["success_rate"],
            "demonstrator": demonstrator,
            "noise": noise,
            "format": fmt,
            "resolution": f"{size}x{size}",
            "workers": workers,
            "core": core_used,
            "threads": 1,
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
