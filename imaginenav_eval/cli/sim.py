"""CLI commands of the simulator side (``sim ...``, ``collect-demos``, ``bench sim``, ``bench demos``).

Module-level imports stay light (typer and the standard library) so ``imaginenav --help`` is fast.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli import options as O
from imaginenav_eval.cli.options import PROGRESS as _PROGRESS
from imaginenav_eval.cli.options import check_size
from imaginenav_eval.cli.options import progress_flag as _progress


def _seeds(text: Optional[str]):
    from imaginenav_eval.evaluation.splits import parse_seed_range

    return None if text is None else parse_seed_range(text)


_PRESET_HELP = "House preset: standard (grid-train/val/test houses) or large (HM3D-scale, grid-val-large)."


def _preset(value: str) -> str:
    """``--house-preset``: the value, or a one-line UserError naming the choices."""
    from imaginenav_data.errors import UserError
    from imaginenav_eval.sim import check_preset

    try:
        return check_preset(value)
    except ValueError as exc:
        raise UserError(f"--house-preset: {exc}") from None


def _print_table(res: dict, as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(res))
        return
    for k, v in res.items():
        if isinstance(v, float):
            v = f"{v:.3f}" if abs(v) < 10 else f"{v:,.1f}"
        typer.echo(f"{k:>24}: {v}")


@O.noise_flags(preset_help=O.NOISE_PRESET_HELP + " With sensor noise, noise.png shows the level view clean "
               "beside the noisy one.")
def sim_show(
    seed: Annotated[int, typer.Option("--seed", help="House seed (any non-negative integer).")] = 0,
    out: Annotated[Path, typer.Option("--out",
                                      help="Output folder (must not exist unless --overwrite).")] = Path("out/house"),
    size: Annotated[int, typer.Option("--size", help="Image width and height in pixels.")] = 128,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    house_preset: Annotated[str, typer.Option("--house-preset", help=_PRESET_HELP)] = "standard",
    noise_args=None,
) -> None:
    """Write pictures of one house and the house itself.

    Top-down map (rooms, objects), a 6-view panorama strip (RGB, depth, semantic), RGB/depth/semantic samples looking down, level and up, the scene as .glb, house.json and card.json.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        if seed < 0:
            raise UserError(f"--seed {seed}: house seeds are non-negative integers")
        check_size(size, hi=2048)
        preset = _preset(house_preset)
        noise = noise_args.build()
        from imaginenav_eval.sim.show import show_house

        card = show_house(seed, out, width=size, height=size, overwrite=overwrite, preset=preset,
                          noise=None if noise.is_none else noise)
        typer.echo(f"{card['scene_id']}: {card['rooms']} rooms, {card['doors']} doors, {card['objects']} objects, "
                   f"{card['triangles']} triangles -> {out}/ ({', '.join(card['files'])})")


def sim_export(
    out: Annotated[Path, typer.Option("--out", help="Output folder (must not exist unless --overwrite).")],
    seeds: Annotated[str, typer.Option("--seeds", help="House seeds: A..B (inclusive), A, or A,B,C.")] = "0..4",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
    house_preset: Annotated[str, typer.Option("--house-preset", help=_PRESET_HELP)] = "standard",
) -> None:
    """Export houses as .glb scenes with a top-down map PNG and a layout JSON each.

    The .glb is y up in metres, as glTF expects: open it in any 3D viewer or load it into another simulator.
    """
    from imaginenav_data.errors import cli_errors

    with cli_errors():
        from imaginenav_eval.sim.show import export_houses

        card = export_houses(_seeds(seeds), out, overwrite=overwrite, progress=_progress(progress),
                             preset=_preset(house_preset))
        n = card["houses"]
        typer.echo(f"{n} house{'s' if n != 1 else ''} ({card['triangles']} triangles) -> {out}/")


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
    pose: Annotated[str, typer.Option("--pose",
                                      help="X,Y,YAW_DEG in the floor frame (yaw counter-clockwise from +x).")],
    seed: Annotated[int, typer.Option("--seed", help="House seed.")] = 0,
    pitch: Annotated[float, typer.Option("--pitch", help="Camera pitch in degrees (+ looks up).")] = 0.0,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 256,
    panorama: Annotated[bool, typer.Option("--panorama", help="Six views at yaw + 60°·i instead of one.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing file.")] = False,
    house_preset: Annotated[str, typer.Option("--house-preset", help=_PRESET_HELP)] = "standard",
) -> None:
    """Render RGB, depth and semantics at any pose of a house (rows: RGB / depth / semantic)."""
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.sim.show import render_views

        if out.exists() and not overwrite:
            raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
        if seed < 0:
            raise UserError(f"--seed {seed}: house seeds are non-negative integers")
        check_size(size, hi=2048)
        render_views(seed, _parse_pose(pose), pitch, size, out, panorama=panorama, preset=_preset(house_preset))
        typer.echo(f"-> {out}")


def sim_episodes(
    out: Annotated[Path, typer.Option("--out", help="Episode file to write (.json or .json.gz).")],
    split: Annotated[Optional[str], typer.Option("--split", help="Split name in datasets/ (grid-train, grid-val, "
                                                 "grid-test, grid-val-large) or a split JSON path.")] = None,
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds instead of the split's: A..B "
                                                 "(inclusive), A, or A,B,C.")] = None,
    task: Annotated[Optional[list[str]], typer.Option("--task", help="Only these tasks (objectnav, insinav, pointnav); "
                                                      "default: the split's.")] = None,
    per_scene: Annotated[Optional[int], typer.Option("--per-scene", help="Episodes per house and task (default: the "
                                                     "split's, or 10).")] = None,
    episode_seed: Annotated[Optional[int], typer.Option("--episode-seed", help="Seed of the episode sampler (default: "
                                                        "the split's, or 0).")] = None,
    goal_images: Annotated[Optional[Path], typer.Option("--goal-images", help="Also write each InsINav goal image as "
                                                        "PNG into this folder.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing file.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
    house_preset: Annotated[Optional[str], typer.Option("--house-preset", help=_PRESET_HELP + " Default: the "
                                                        "split's, or standard.", show_default=False)] = None,
) -> None:
    """Write ObjectNav / InsINav / PointNav episode files (Habitat ObjectNav-v1-like JSON).

    With --split and no overrides, the episodes are checked against the checksum recorded in the split file, so a change of the generator is reported instead of silently giving new episodes.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.evaluation.splits import episodes_checksum, load_split
        from imaginenav_eval.sim.episodes import TASKS, generate_split_episodes, save_episodes, write_goal_images

        if split is None and seeds is None:
            raise UserError("give --split NAME or --seeds A..B")
        if not (out.name.endswith(".json") or out.name.endswith(".json.gz")):
            raise UserError(f"{out}: episode files end in .json or .json.gz")
        if out.exists() and not overwrite:
            raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
        if out.is_dir():
            raise UserError(f"{out}: is a folder, not a file")
        sp = load_split(split) if split else None
        if sp is not None:
            sp.check_version()
        preset = _preset(house_preset) if house_preset is not None else (sp.preset if sp else "standard")
        if sp is not None and preset != sp.preset:
            raise UserError(f"--house-preset {preset}: the split {sp.name} holds {sp.preset} houses")
        house_seeds = _seeds(seeds) if seeds is not None else sp.seeds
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
        if ep_seed < 0:
            raise UserError(f"--episode-seed {ep_seed}: seeds are non-negative integers")
        if goal_images is not None:
            if goal_images.exists() and not goal_images.is_dir():
                raise UserError(f"{goal_images}: is a file, not a folder")
            if goal_images.exists() and not overwrite:
                raise UserError(f"{goal_images}: output already exists (pass --overwrite to replace it)")
        episodes, houses, counts = generate_split_episodes(house_seeds, eps_per, ep_seed, progress=_progress(progress),
                                                           preset=preset)
        dicts = [e.to_json(houses[e.seed]) for e in episodes]
        exact_split = sp is not None and seeds is None and not task and per_scene is None and episode_seed is None
        checksum = episodes_checksum(dicts)
        if exact_split and sp.checksums.get("episodes") and sp.checksums["episodes"] != checksum:
            raise UserError(f"{sp.path}: the generator now gives different episodes than the split recorded "
                            f"(sha256 {checksum[:12]} != {sp.checksums['episodes'][:12]}); bump GENERATOR_VERSION")
        if goal_images is not None:  # first, so that a failure here leaves no episode file
            n = write_goal_images(episodes, houses, goal_images, overwrite=overwrite)
            typer.echo(f"{n} InsINav goal images -> {goal_images}/")
        save_episodes(out, episodes, houses, split=sp.name if sp else None,
                      house_seeds=[min(house_seeds), max(house_seeds)], episode_seed=ep_seed, episodes_sha256=checksum)
        per = ", ".join(f"{n} {t}" for t, n in counts.items())
        typer.echo(f"{len(episodes)} episodes ({per}) in {len(house_seeds)} houses -> {out} (sha256 {checksum[:12]})")


@O.noise_flags("--sim-noise", preset_help=(
    "Simulator noise preset (not --noise, the demonstrator's action noise): none or pointnav-2020 (redwood-like "
    "depth x1, Gaussian RGB 0.1, LoCoBot actuation x0.5, no sliding). The options below override its parts; "
    "--odometry must stay true (the demonstrators drive by the true pose). Recorded in the card; seeded per episode "
    "from --seed."))
def collect_demos(
    out: Annotated[Path, typer.Option("--out", help="Output trajectory dataset folder.")],
    split: Annotated[str, typer.Option("--split", help="Split whose houses to use (datasets/NAME.json or a "
                                       "path).")] = "grid-train",
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds instead of the split's: A..B "
                                                 "(inclusive), A, or A,B,C.")] = None,
    episodes_file: Annotated[Optional[Path], typer.Option("--episodes-file", help="Play the episodes of this file "
                                                          "(from `sim episodes`), in file order, instead of "
                                                          "sampling.")] = None,
    episodes: Annotated[Optional[int], typer.Option("--episodes", "-n", help="Episodes to record (default: 100, or all "
                                                    "of --episodes-file). Houses are taken in split "
                                                    "order.", show_default=False)] = None,
    per_house: Annotated[int, typer.Option("--episodes-per-house", help="Episodes sampled per house.")] = 10,
    episode_seed: Annotated[Optional[int], typer.Option("--episode-seed", help="Seed of the episode sampler (default: "
                                                        "the split's episode_seed, or 0 with "
                                                        "--seeds).", show_default=False)] = None,
    demonstrator: Annotated[str, typer.Option("--demonstrator", help="human-like (explores like Habitat-Web humans) or "
                                              "shortest-path (oracle expert).")] = "human-like",
    task: Annotated[str, typer.Option("--task", help="objectnav, insinav, or pointnav (shortest-path only; 1-8 m "
                                      "goals).")] = "objectnav",
    noise: Annotated[float, typer.Option("--noise", help="shortest-path: probability of executing a random action "
                                         "while recording the expert's label (the demonstrator's action noise; "
                                         "simulator noise is --sim-noise).")] = 0.0,
    size: Annotated[int, typer.Option("--size", help="Image width and height in pixels.")] = 128,
    fmt: Annotated[str, typer.Option("--format", help="parquet (fast) or lerobot (LeRobot v3.0 dataset).")] = "parquet",
    video: Annotated[bool, typer.Option("--video", help="lerobot only: store RGB/depth as (lossy) videos.")] = False,
    workers: Annotated[int, typer.Option("-j", "--workers",
                                         help="Worker processes (the output is identical for any -j).")] = 1,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the demonstrator's own randomness.")] = 0,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step limit per episode.")] = 500,
    only_successful: Annotated[bool, typer.Option("--only-successful", help="Keep successful episodes only.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
    noise_args=None,
) -> None:
    """Record demonstration trajectories in the simulator.

    Per frame: RGB, depth, pose and the action taken; per episode: scene, goal, success. Written as a parquet or LeRobot dataset with card.json and trajectories.png (maps of the first episodes). The demonstrators see the target through the simulator's semantic map (privileged semantics).
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.demonstrators.collect import CollectOptions, load_given_episodes
        from imaginenav_eval.demonstrators.collect import collect_demos as run
        from imaginenav_eval.evaluation.splits import load_split

        if out.exists() and not out.is_dir():
            raise UserError(f"{out}: is a file, not a folder")
        given = source = None
        house_seeds = None
        preset = "standard"
        ep_seed = 0 if episode_seed is None else episode_seed
        if episodes_file is not None:
            if seeds is not None:
                raise UserError("--episodes-file and --seeds exclude each other")
            given = load_given_episodes(episodes_file, demonstrator)
            source = {"episodes_file": str(episodes_file)}
        elif seeds is not None:
            house_seeds = _seeds(seeds)
            source = {"seeds": seeds, "episode_seed": ep_seed}
        else:
            sp = load_split(split)
            if sp.name not in ("grid-train", "grid-train-large"):
                print(f"imaginenav: warning: recording demonstrations in {sp.name} houses; keep them out of "
                      "training data if you evaluate on that split", file=sys.stderr)
            house_seeds, preset = sp.seeds, sp.preset
            ep_seed = sp.episode_seed if episode_seed is None else episode_seed
            source = {"split": sp.name, "episode_seed": ep_seed}
        sim_noise = noise_args.build()
        n = episodes if episodes is not None else (len(given) if given is not None else 100)
        cfg = CollectOptions(demonstrator=demonstrator, task=task, episodes=n, episodes_per_house=per_house,
                            episode_seed=ep_seed, seed=seed, size=size, noise=noise, only_successful=only_successful,
                            max_steps=max_steps, preset=preset,
                            sim_noise=None if sim_noise.is_none else sim_noise.to_json())
        summary = run(out, cfg, house_seeds=house_seeds, given=given, fmt=fmt, workers=workers, overwrite=overwrite,
                      video=video, progress=_progress(progress), source=source)
        from imaginenav_eval.demonstrators.collect import summary_line

        typer.echo(summary_line(summary, out))


@O.noise_flags(preset_help=O.NOISE_PRESET_HELP + " Other than none: the agent steps are timed with and "
               "without it, interleaved (steps_per_s_noise, noise_speed_ratio).")
def bench_sim(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    frames: Annotated[int, typer.Option("--frames", help="Single views to render.")] = 3000,
    panoramas: Annotated[int, typer.Option("--panoramas", help="Six-view panoramas to render.")] = 500,
    steps: Annotated[int, typer.Option("--steps", help="Agent steps (with rendering) to time.")] = 3000,
    houses: Annotated[int, typer.Option("--houses", help="Houses for the per-house set-up timings.")] = 20,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    seed: Annotated[int, typer.Option("--seed", help="House seed used for rendering and steps.")] = 0,
    core: Annotated[Optional[int], typer.Option("--core",
                                                help="Pin to this CPU core (default: the first allowed).")] = None,
    house_preset: Annotated[str, typer.Option("--house-preset", help=_PRESET_HELP)] = "standard",
    noise_args=None,
) -> None:
    """Measure the simulator on one core.

    Frames/s for RGB+depth+semantic single views, 6-view panoramas/s, agent steps/s, and seconds per house: house_s_mean for generation + navigation grid + every goal category's distance field, house_render_s_mean for the mesh + renderer + first frame in a GL context the houses share, house_setup_s_mean for both.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.sim.bench import run_sim_bench

        for name, v in (("--frames", frames), ("--panoramas", panoramas), ("--steps", steps), ("--houses", houses)):
            if v < 1:
                raise UserError(f"{name} {v}: must be at least 1")
        if seed < 0:
            raise UserError(f"--seed {seed}: house seeds are non-negative integers")
        check_size(size, hi=2048)
        preset = _preset(house_preset)
        noise = noise_args.build()
        res = run_sim_bench(frames=frames, panoramas=panoramas, steps=steps, houses=houses, size=size, seed=seed,
                            core=core, preset=preset, noise=None if noise.is_none else noise)
        _print_table(res, as_json)


def bench_demos(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes to record in each of the two runs.")] = 30,
    per_house: Annotated[int, typer.Option("--episodes-per-house", help="Episodes per house in the many-house "
                                           "run.")] = 2,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    demonstrator: Annotated[str, typer.Option("--demonstrator", help="human-like (ObjectNav) or shortest-path "
                                              "(PointNav).")] = "human-like",
    noise: Annotated[float, typer.Option("--noise", help="shortest-path: action noise, as collect-demos "
                                         "--noise.")] = 0.0,
    fmt: Annotated[str, typer.Option("--format", help="parquet or lerobot.")] = "parquet",
    workers: Annotated[int, typer.Option("-j", "--workers", help="Worker processes (1: this process, pinned to one "
                                         "core).")] = 1,
    core: Annotated[Optional[int], typer.Option("--core",
                                                help="Pin to this CPU core (default: the first allowed).")] = None,
) -> None:
    """Measure collect-demos end to end (render + demonstrator + write) on one house and over many.

    Two runs of -n episodes: --episodes-per-house per house over grid-train houses, and all in one of those houses (the one of median navigable area). Prints both frames/s, their ratio (slowdown = one-house / many-house frames/s; 1.0 means per-house set-up costs nothing) and the CPU time of a house's set-up. With -j 1 (default) on one core.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.demonstrators.collect import bench_collect

        if fmt not in ("parquet", "lerobot"):
            raise UserError(f"--format {fmt!r}: choose parquet or lerobot")
        res = bench_collect(episodes=episodes, size=size, demonstrator=demonstrator, fmt=fmt, core=core,
                            episodes_per_house=per_house, noise=noise, workers=workers)
        _print_table(res, as_json)


def eval_label_ceiling(
    out: Annotated[Path, typer.Option("--out", help="Output folder (summary.json card, summary.md, ceiling.png).")],
    split: Annotated[str, typer.Option("--split", help="Split whose houses the demonstrator plays (its episode "
                                       "sampling).")] = "grid-val",
    houses: Annotated[int, typer.Option("--houses", help="The split's first N houses.")] = 4,
    per_house: Annotated[int, typer.Option("--episodes-per-house", help="Human-like ObjectNav episodes per house "
                                           "(many, so that poses recur across episodes).")] = 160,
    states: Annotated[int, typer.Option("--states", help="Pairs scored per episode (among those the pair rule "
                                        "keeps).")] = 10,
    draw_states: Annotated[int, typer.Option("--draw-states", help="Of those, pairs per episode replayed for the "
                                             "state-aware ceiling (0: none).")] = 1,
    draws: Annotated[int, typer.Option("--draws", help="Fresh continuations per replayed pair.")] = 6,
    radius: Annotated[float, typer.Option("--radius", help="Pose neighbours: within this many metres ...")] = 0.25,
    max_yaw: Annotated[float, typer.Option("--max-yaw", help="... and degrees of heading.")] = 15.0,
    min_neighbours: Annotated[int, typer.Option("--min-neighbours", help="Pairs with fewer neighbours are not "
                                                "scored by the neighbour study.")] = 3,
    horizon: Annotated[int, typer.Option("--horizon", help="T, as in build-dataset.")] = 11,
    w2i: Annotated[Optional[Path], typer.Option("--w2i", help="A Where2Imagine run or checkpoint to score on the "
                                                "same pairs and draws.")] = None,
    size: Annotated[int, typer.Option("--size", help="Image size of the demonstrations (as collect-demos).")] = 128,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the demonstrator (collect-demos' --seed), of the "
                                      "sampled pairs and of the bootstrap.")] = 0,
    workers: Annotated[int, typer.Option("-j", "--workers", help="Worker processes (the same result for any "
                                         "-j).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """How predictable the Where2Imagine label is, from the human-like demonstrator's own behaviour.

    Two studies on the same pairs. Pose neighbours: each pair predicted by the median label of other episodes' pairs at nearly the same pose in the same house; a view is a function of the pose, so a model of O_t alone can do little better. State-aware ceiling: pairs replayed with the demonstrator's randomness up to t and fresh randomness after it (--draws times); each draw predicted by the others of its pair. MAE gains over predicting the mean with 95 % CIs, Δθ class accuracy over the majority, and --w2i's on the same pairs. The demonstrator uses privileged semantics, as in collect-demos.
    """  # noqa: E501
    import time

    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.demonstrators.ceiling import CeilingOptions, label_ceiling, write_ceiling

        if out.exists() and not overwrite:
            raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
        if workers < 1:
            raise UserError(f"-j {workers}: must be at least 1")
        if w2i is not None and not w2i.exists():
            raise UserError(f"--w2i {w2i}: no such run or checkpoint")
        cfg = CeilingOptions(split=split, houses=houses, episodes_per_house=per_house, states=states,
                             draw_states=draw_states, draws=draws, radius_m=radius, max_yaw_deg=max_yaw,
                             min_neighbours=min_neighbours, seed=seed, size=size, horizon=horizon)
        t0 = time.perf_counter()
        result, sts = label_ceiling(cfg, w2i=w2i, workers=workers, progress=_progress(progress))
        write_ceiling(out, cfg, result, sts, w2i=w2i, seconds=time.perf_counter() - t0, overwrite=overwrite)
        parts = []
        studies = [("neighbours", "neighbours"), ("ceiling", "ceiling")] + [("neighbours", "model")] * bool(w2i)
        for study, name in studies:
            d = result[study].get("dims")
            if d:
                parts.append(f"{name} " + ", ".join(f"{k} {100 * d[k][f'gain_{name}']['value']:.1f} %" for k in d))
        typer.echo(f"{result['pool_pairs']} pairs of {result['episodes']} episodes; MAE gain over the mean: "
                   + "; ".join(parts) + f" -> {out}")
