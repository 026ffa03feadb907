"""CLI commands of the simulator side (``sim show``, ``sim episodes``, ``bench sim``, ``collect-demos``).

Module-level imports stay light (typer and the standard library) so ``imaginenav --help`` is fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer


def sim_show(
    seed: Annotated[int, typer.Option("--seed", help="House seed (any non-negative integer).")] = 0,
    out: Annotated[Path, typer.Option("--out", help="Output folder (must not exist unless --overwrite).")] = Path("out/house"),
    size: Annotated[int, typer.Option("--size", help="Image width and height in pixels.")] = 128,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
) -> None:
    """Write pictures of one house: top-down map (rooms, objects), a 6-view panorama strip
    (RGB, depth, semantic), RGB/depth/semantic samples looking down/level/up, the scene as .glb,
    and house.json + card.json."""
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        if seed < 0:
            raise UserError(f"--seed {seed}: house seeds are non-negative integers")
        if not 16 <= size <= 2048:
            raise UserError(f"--size {size}: choose 16..2048 pixels")
        from imaginenav_eval.sim.show import show_house

        card = show_house(seed, out, width=size, height=size, overwrite=overwrite)
        typer.echo(f"{card['scene_id']}: {card['rooms']} rooms, {card['doors']} doors, {card['objects']} objects, "
                   f"{card['triangles']} triangles -> {out}/ ({', '.join(card['files'])})")


def sim_export(
    out: Annotated[Path, typer.Option("--out", help="Output folder (must not exist unless --overwrite).")],
    seeds: Annotated[str, typer.Option("--seeds", help="House seeds: A..B (inclusive), A, or A,B,C.")] = "0..4",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
) -> None:
    """Export houses as .glb scenes (y up, metres) with a top-down map PNG and a JSON layout each,
    to open in any 3D viewer or load into another simulator."""
    from imaginenav_data.errors import cli_errors

    with cli_errors():
        from imaginenav_eval.sim.show import export_houses
        from imaginenav_eval.splits import parse_seed_range

        card = export_houses(parse_seed_range(seeds), out, overwrite=overwrite)
        typer.echo(f"{card['houses']} houses ({card['triangles']} triangles) -> {out}/")


def _parse_pose(text: str) -> tuple[float, float, float]:
    import math

    from imaginenav_data.errors import UserError

    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise UserError(f"--pose {text!r}: expected X,Y,YAW_DEG (metres, metres, degrees), e.g. 3.2,1.5,90")
    return vals


def sim_render(
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")],
    pose: Annotated[str, typer.Option("--pose", help="X,Y,YAW_DEG in the floor frame (yaw counter-clockwise from +x).")],
    seed: Annotated[int, typer.Option("--seed", help="House seed.")] = 0,
    pitch: Annotated[float, typer.Option("--pitch", help="Camera pitch in degrees (+ looks up).")] = 0.0,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 256,
    panorama: Annotated[bool, typer.Option("--panorama", help="Six views at yaw + 60°·i instead of one.")] = False,
) -> None:
    """Render RGB, depth and semantics at any pose of a house (rows: RGB / depth / semantic)."""
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.sim.show import render_views

        if not 16 <= size <= 2048:
            raise UserError(f"--size {size}: choose 16..2048 pixels")
        render_views(seed, _parse_pose(pose), pitch, size, out, panorama=panorama)
        typer.echo(f"-> {out}")


def sim_episodes(
    out: Annotated[Path, typer.Option("--out", help="Episode file to write (.json or .json.gz).")],
    split: Annotated[Optional[str], typer.Option("--split", help="Split name in datasets/ (grid-train, grid-val, grid-test) or a split JSON path.")] = None,
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds instead of the split's: A..B (inclusive), A, or A,B,C.")] = None,
    task: Annotated[Optional[list[str]], typer.Option("--task", help="Only these tasks (objectnav, insinav, pointnav); default: the split's.")] = None,
    per_scene: Annotated[Optional[int], typer.Option("--per-scene", help="Episodes per house and task (default: the split's, or 10).")] = None,
    episode_seed: Annotated[Optional[int], typer.Option("--episode-seed", help="Seed of the episode sampler (default: the split's, or 0).")] = None,
) -> None:
    """Write ObjectNav / InsINav / PointNav episode files (Habitat ObjectNav-v1-like JSON).

    With --split and no overrides, the episodes are checked against the checksum recorded in the
    split file, so a change of the generator is reported instead of silently giving new episodes."""
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.sim import GENERATOR_VERSION
        from imaginenav_eval.sim.episodes import TASKS, generate_split_episodes, save_episodes
        from imaginenav_eval.splits import episodes_checksum, load_split, parse_seed_range

        if split is None and seeds is None:
            raise UserError("give --split NAME or --seeds A..B")
        sp = load_split(split) if split else None
        if sp is not None and sp.generator_version != GENERATOR_VERSION:
            raise UserError(f"{sp.path}: field 'generator_version' is {sp.generator_version!r} but the simulator is "
                            f"{GENERATOR_VERSION!r}")
        house_seeds = parse_seed_range(seeds) if seeds else sp.seeds
        eps_per = dict(sp.episodes_per_scene) if sp else {"objectnav": 10}
        for t in task or []:
            if t not in TASKS:
                raise UserError(f"--task {t!r}: choose from {', '.join(TASKS)}")
            eps_per.setdefault(t, 10)
        if task:
            eps_per = {t: eps_per[t] for t in task}
        if per_scene is not None:
            if per_scene <= 0:
                raise UserError(f"--per-scene {per_scene}: must be positive")
            eps_per = {t: per_scene for t in eps_per}
        ep_seed = episode_seed if episode_seed is not None else (sp.episode_seed if sp else 0)
        if not (str(out).endswith(".json") or str(out).endswith(".json.gz")):
            raise UserError(f"{out}: episode files end in .json or .json.gz")
        episodes, houses, counts = generate_split_episodes(house_seeds, eps_per, ep_seed)
        dicts = [e.to_json(houses[e.seed]) for e in episodes]
        exact_split = sp is not None and seeds is None and not task and per_scene is None and episode_seed is None
        checksum = episodes_checksum(dicts)
        if exact_split and sp.checksums.get("episodes") and sp.checksums["episodes"] != checksum:
            raise UserError(f"{sp.path}: the generator now gives different episodes than the split recorded "
                            f"(sha256 {checksum[:12]} != {sp.checksums['episodes'][:12]}); bump GENERATOR_VERSION")
        save_episodes(out, episodes, houses, split=sp.name if sp else None, house_seeds=[min(house_seeds), max(house_seeds)],
                      episode_seed=ep_seed, episodes_sha256=checksum)
        per = ", ".join(f"{n} {t}" for t, n in counts.items())
        typer.echo(f"{len(episodes)} episodes ({per}) in {len(house_seeds)} houses -> {out} (sha256 {checksum[:12]})")


def bench_sim(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    frames: Annotated[int, typer.Option("--frames", help="Single views to render.")] = 3000,
    panoramas: Annotated[int, typer.Option("--panoramas", help="Six-view panoramas to render.")] = 500,
    steps: Annotated[int, typer.Option("--steps", help="Agent steps (with rendering) to time.")] = 3000,
    houses: Annotated[int, typer.Option("--houses", help="Houses to generate for the generation timing.")] = 20,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    seed: Annotated[int, typer.Option("--seed", help="House seed used for rendering and steps.")] = 0,
    core: Annotated[Optional[int], typer.Option("--core", help="Pin to this CPU core (default: the first allowed).")] = None,
) -> None:
    """Measure the simulator on one core: frames/s for RGB+depth+semantic single views, 6-view
    panoramas/s, agent steps/s, and house generation + navigation grid + distance fields per house."""
    from imaginenav_data.errors import cli_errors

    with cli_errors():
        from imaginenav_eval.sim.bench import run_sim_bench

        res = run_sim_bench(frames=frames, panoramas=panoramas, steps=steps, houses=houses, size=size, seed=seed,
                            core=core)
        if as_json:
            typer.echo(json.dumps(res))
        else:
            for k, v in res.items():
                if isinstance(v, float):
                    v = f"{v:.3f}" if abs(v) < 10 else f"{v:,.1f}"
                typer.echo(f"{k:>24}: {v}")


def collect_demos(
    out: Annotated[Path, typer.Option("--out", help="Output trajectory dataset folder.")],
    split: Annotated[str, typer.Option("--split", help="Split whose houses to use (datasets/NAME.json or a path).")] = "grid-train",
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds instead of the split's: A..B (inclusive), A, or A,B,C.")] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Number of episodes to record (houses taken in split order).")] = 100,
    per_house: Annotated[int, typer.Option("--episodes-per-house", help="Episodes sampled per house.")] = 10,
    demonstrator: Annotated[str, typer.Option("--demonstrator", help="human-like (explores like Habitat-Web humans) or shortest-path (oracle expert).")] = "human-like",
    task: Annotated[str, typer.Option("--task", help="objectnav, insinav, or pointnav (shortest-path only; 1-8 m goals).")] = "objectnav",
    noise: Annotated[float, typer.Option("--noise", help="shortest-path: probability of executing a random action while recording the expert's label.")] = 0.0,
    size: Annotated[int, typer.Option("--size", help="Image width and height in pixels.")] = 128,
    fmt: Annotated[str, typer.Option("--format", help="parquet (fast) or lerobot (LeRobot v3.0 dataset).")] = "parquet",
    video: Annotated[bool, typer.Option("--video", help="lerobot only: store RGB/depth as (lossy) videos.")] = False,
    workers: Annotated[int, typer.Option("-j", "--workers", help="Worker processes (output is identical for any -j).")] = 1,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the episode sampler and the demonstrator.")] = 0,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step limit per episode.")] = 500,
    only_successful: Annotated[bool, typer.Option("--only-successful", help="Keep successful episodes only.")] = False,
    episodes_file: Annotated[Optional[Path], typer.Option("--episodes-file", help="Play the episodes of this file (from `sim episodes`) instead of sampling new ones.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
) -> None:
    """Record demonstration trajectories in the simulator (RGB, depth, pose, action per frame)
    as a parquet or LeRobot dataset with a card.json. The demonstrators see the target through
    the simulator's semantic map (privileged semantics)."""
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.collect import CollectConfig, collect_demos as run
        from imaginenav_eval.splits import load_split, parse_seed_range

        if fmt not in ("parquet", "lerobot"):
            raise UserError(f"--format {fmt!r}: choose parquet or lerobot")
        if not 16 <= size <= 1024:
            raise UserError(f"--size {size}: choose 16..1024 pixels")
        if per_house <= 0:
            raise UserError(f"--episodes-per-house {per_house}: must be positive")
        house_seeds = parse_seed_range(seeds) if seeds else load_split(split).seeds
        cfg = CollectConfig(demonstrator=demonstrator, task=task, episodes=episodes, episodes_per_house=per_house,
                            size=size, seed=seed, noise=noise, only_successful=only_successful, max_steps=max_steps)
        summary = run(out, house_seeds, cfg, fmt=fmt, workers=workers, overwrite=overwrite, video=video,
                      split=None if (seeds or episodes_file) else split, episodes_file=episodes_file)
        typer.echo(f"{summary['episodes']} episodes, {summary['frames']} frames from {summary['houses']} houses, "
                   f"success {summary['success_rate']:.1%}, SPL {summary['spl_mean']:.3f}, "
                   f"{summary['frames_per_s']:.0f} frames/s -> {out}")


def bench_demos(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes to record.")] = 30,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    demonstrator: Annotated[str, typer.Option("--demonstrator", help="human-like or shortest-path.")] = "human-like",
    fmt: Annotated[str, typer.Option("--format", help="parquet or lerobot.")] = "parquet",
    core: Annotated[Optional[int], typer.Option("--core", help="Pin to this CPU core (default: the first allowed).")] = None,
) -> None:
    """Measure collect-demos end to end (render + demonstrator + write) on one core."""
    from imaginenav_data.errors import cli_errors

    with cli_errors():
        from imaginenav_eval.collect import bench_collect

        res = bench_collect(episodes=episodes, size=size, demonstrator=demonstrator, fmt=fmt, core=core)
        if as_json:
            typer.echo(json.dumps(res))
        else:
            for k, v in res.items():
                typer.echo(f"{k:>20}: {v:,.1f}" if isinstance(v, float) else f"{k:>20}: {v}")
