"""``imaginenav bench dataset``: trajectory I/O and build-dataset speed on a synthetic trajectory set.

Measured (wall clock, this machine):
  * trajectory parquet write (frames/s) and read back through ``read_trajectories`` (frames/s);
  * LeRobot trajectory write through ``LeRobotDataset`` (frames/s, image mode) and read back;
  * build-dataset parquet → parquet pairs/s on 1 worker at the source size (PNG bytes passed
    through), on 1 worker with ``--image-size`` (resize + PNG re-encode), and with ``-j N``;
  * build-dataset LeRobot → parquet pairs/s on 1 worker.
Synthetic episodes are generated before each timed write; only the writer calls are timed.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from imaginenav_data.synthetic import synthetic_episode


def _write(path: Path, fmt: str, episodes: int, frames: int, size: int, seed: int) -> float:
    from imaginenav_data.trajectories import open_trajectory_writer

    spent = 0.0
    w = open_trajectory_writer(path, format=fmt, fps=10, meta={"generator": "bench"})
    try:
        for i in range(episodes):
            ep = synthetic_episode(i, n_frames=frames, height=size, width=size, seed=seed)
            t = time.perf_counter()
            w.write(ep)
            spent += time.perf_counter() - t
        t = time.perf_counter()
        w.close()
        spent += time.perf_counter() - t
    except BaseException:
        w.abort()
        raise
    return spent


def _read(path: Path) -> tuple[float, int]:
    from imaginenav_data.trajectories import read_trajectories

    t = time.perf_counter()
    n = sum(ep.num_frames for ep in read_trajectories(path))
    return time.perf_counter() - t, n


def _build(src: Path, out: Path, workers: int, image_size=None) -> dict:
    from imaginenav_data.pair_rule import PairOptions
    from imaginenav_data.pairs import BuildOptions, build_pair_dataset

    t = time.perf_counter()
    card = build_pair_dataset(src, out, BuildOptions(pair=PairOptions(image_size=image_size), workers=workers),
                              progress=False)
    wall = time.perf_counter() - t
    return {
        "pairs": card["counts"]["kept_total"],
        "frames": card["counts"]["frames_read"],
        "loop_s": card["timing"]["seconds"],
        "wall_s": round(wall, 3),
        "pairs_per_s": round(card["counts"]["kept_total"] / max(card["timing"]["seconds"], 1e-9), 1),
        "pairs_per_s_wall": round(card["counts"]["kept_total"] / max(wall, 1e-9), 1),
    }


def run_bench(*, episodes: int = 40, frames: int = 100, size: int = 128, workers: int = 2,
              lerobot_episodes: int | None = None, resize: int = 96, seed: int = 0, workdir=None,
              log=print) -> dict:
    """Run the benchmark; returns one JSON-able dict of results."""
    lerobot_episodes = episodes if lerobot_episodes is None else lerobot_episodes
    root = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="imaginenav-bench-"))
    root.mkdir(parents=True, exist_ok=True)
    res: dict = {
        "setup": {"episodes": episodes, "frames_per_episode": frames, "image_size": f"{size}x{size}",
                  "lerobot_episodes": lerobot_episodes, "workers": workers, "cpus": os.cpu_count(), "seed": seed},
    }
    try:
        n = episodes * frames
        log(f"bench: writing {episodes} x {frames} synthetic frames at {size}x{size} as parquet ...")
        s = _write(root / "traj_parquet", "parquet", episodes, frames, size, seed)
        res["trajectory_parquet_write"] = {"frames": n, "seconds": round(s, 3), "frames_per_s": round(n / s, 1)}
        s, nr = _read(root / "traj_parquet")
        res["trajectory_parquet_read"] = {"frames": nr, "seconds": round(s, 3), "frames_per_s": round(nr / s, 1)}
        log("bench: build-dataset parquet -> parquet, 1 worker ...")
        res["build_parquet_j1"] = _build(root / "traj_parquet", root / "pairs_j1", 1)
        log(f"bench: build-dataset parquet -> parquet, 1 worker, --image-size {resize} ...")
        res[f"build_parquet_j1_resize{resize}"] = _build(root / "traj_parquet", root / "pairs_rs", 1, (resize, resize))
        log(f"bench: build-dataset parquet -> parquet, -j {workers} ...")
        res[f"build_parquet_j{workers}"] = _build(root / "traj_parquet", root / f"pairs_j{workers}", workers)
        if lerobot_episodes > 0:
            nl = lerobot_episodes * frames
            log(f"bench: writing {lerobot_episodes} x {frames} frames through LeRobotDataset (image mode) ...")
            t = time.perf_counter()
            from imaginenav_data.lerobot_trajectories import import_lerobot

            import_lerobot()
            res["lerobot_import_s"] = round(time.perf_counter() - t, 2)
            s = _write(root / "traj_lerobot", "lerobot", lerobot_episodes, frames, size, seed)
            res["trajectory_lerobot_write"] = {"frames": nl, "seconds": round(s, 3), "frames_per_s": round(nl / s, 1)}
            s, nr = _read(root / "traj_lerobot")
            res["trajectory_lerobot_read"] = {"frames": nr, "seconds": round(s, 3), "frames_per_s": round(nr / s, 1)}
            log("bench: build-dataset lerobot -> parquet, 1 worker ...")
            res["build_lerobot_j1"] = _build(root / "traj_lerobot", root / "pairs_lr", 1)
    finally:
        if not workdir:
            shutil.rmtree(root, ignore_errors=True)
    return res


def format_table(res: dict) -> str:
    setup = res["setup"]
    lines = [
        f"imaginenav bench dataset: {setup['episodes']} episodes x {setup['frames_per_episode']} frames at "
        f"{setup['image_size']}, {setup['cpus']} CPUs",
        f"{'measurement':<46} {'count':>8} {'seconds':>9} {'rate':>14}",
    ]
    for key, label in (("trajectory_parquet_write", "trajectory parquet write"),
                       ("trajectory_parquet_read", "trajectory parquet read (read_trajectories)"),
                       ("trajectory_lerobot_write", "trajectory LeRobot write (LeRobotDataset)"),
                       ("trajectory_lerobot_read", "trajectory LeRobot read (LeRobotDataset)")):
        if key in res:
            r = res[key]
            lines.append(f"{label:<46} {r['frames']:>8} {r['seconds']:>9.2f} {r['frames_per_s']:>8.0f} frm/s")
    for key in sorted(k for k in res if k.startswith("build_")):
        r = res[key]
        label = "build-dataset " + key[len("build_"):].replace("_", " ")
        lines.append(f"{label:<46} {r['pairs']:>8} {r['loop_s']:>9.2f} {r['pairs_per_s']:>8.0f} pairs/s")
    lines.append("(build rates exclude listing, plots and the card; 'wall_s' in --json includes them)")
    return "\n".join(lines)
