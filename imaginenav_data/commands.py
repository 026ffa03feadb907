"""CLI commands of the data side (``build-dataset``, ``bench dataset``). Heavy imports stay inside."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_data.errors import UserError, cli_errors


class OutFormat(str, Enum):
    parquet = "parquet"
    lerobot = "lerobot"


class InFormat(str, Enum):
    auto = "auto"
    parquet = "parquet"
    lerobot = "lerobot"
    habitat_web = "habitat_web"


class PoseLayout(str, Enum):
    xy_yaw = "xy_yaw"
    habitat = "habitat"


class DepthUnit(str, Enum):
    m = "m"
    mm = "mm"


def _parse_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise UserError(f"--depth-range must be MIN,MAX in metres (e.g. 0.5,5.0), got {text!r}") from None
    return lo, hi


def _parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    t = text.lower().replace(" ", "")
    try:
        if "x" in t:
            w, h = (int(v) for v in t.split("x"))
        else:
            w = h = int(t)
    except ValueError:
        raise UserError(f"--image-size must be N or WxH (e.g. 128 or 160x120), got {text!r}") from None
    if w < 1 or h < 1:
        raise UserError(f"--image-size must be positive, got {text!r}")
    return w, h


def build_dataset(
    input: Annotated[Path, typer.Argument(metavar="INPUT", help="Trajectories: our parquet folder/file, a LeRobot dataset root "
                                               "(ours or foreign), or a Habitat-Web folder / *.json.gz.",
                                          show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (train/, val/, card.json, plots).",
                                      show_default=False)],
    horizon: Annotated[int, typer.Option(help="T: the target is the pose T steps after O_t.")] = 11,
    min_mean_depth: Annotated[float, typer.Option(
        help="Drop O_t whose mean normalised depth ((clip(d,min,max)-min)/(max-min)) is below this.")] = 0.3,
    depth_range: Annotated[str, typer.Option(help="MIN,MAX metres used to normalise depth (Habitat's sensor range).")]
    = "0.5,5.0",
    max_dtheta: Annotated[float, typer.Option(
        help="Drop pairs with |Δθ| above this many degrees (Δθ wrapped to ±180°, so 330° on the spot is -30°).")]
    = 30.0,
    min_displacement: Annotated[float, typer.Option(
        "--min-displacement", metavar="METRES",
        help="Drop pairs whose target is nearer than this to O_t (after the |Δθ| filter; 0 = off). "
             "E.g. 0.05 drops look-around pairs that end where they started.")] = 0.0,
    format: Annotated[OutFormat, typer.Option("--format", help="Pair dataset format.")] = OutFormat.parquet,
    image_size: Annotated[Optional[str], typer.Option(
        help="Resize O_t to N (square) or WxH with INTER_AREA; default: keep the source size.",
        show_default=False)] = None,
    val_fraction: Annotated[float, typer.Option(
        help="Fraction of SCENES held out as val (no scene is in both splits).")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of the scene split and of the plotted samples.")] = 0,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes.")] = 1,
    skip_bad_episodes: Annotated[bool, typer.Option(
        "--skip-bad-episodes", help="Skip unreadable/invalid episodes (listed in the card) instead of failing.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace OUT if it exists (once the new one is complete).")]
    = False,
    input_format: Annotated[InFormat, typer.Option(help="Input layout; auto-detected by default.")] = InFormat.auto,
    rgb_key: Annotated[Optional[str], typer.Option(help="LeRobot input: RGB camera feature.", show_default=False)] = None,
    depth_key: Annotated[Optional[str], typer.Option(help="LeRobot input: depth camera feature.", show_default=False)]
    = None,
    pose_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: pose/odometry state feature \\[default: ours, else observation.state].", show_default=False)] = None,
    pose_layout: Annotated[Optional[PoseLayout], typer.Option(
        help="LeRobot input: xy_yaw = state[0:3] is x, y, yaw (floor frame, rad); "
             "habitat = state[0:7] is x, y, z, qx, qy, qz, qw (Habitat frame) "
             "\\[default: our datasets' own layout, else habitat if the state is named x,y,z,qx,qy,qz,qw, "
             "else xy_yaw].", show_default=False)] = None,
    depth_unit: Annotated[DepthUnit, typer.Option(
        help="LeRobot input: unit of a depth feature that is not a declared depth map.")] = DepthUnit.m,
    scene_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: per-frame feature holding the scene id \\[default: our metadata, else the episode index].",
        show_default=False)] = None,
    action_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: discrete action feature \\[default: 'action' if it holds integer codes].",
        show_default=False)] = None,
    habitat_frames: Annotated[Optional[Path], typer.Option(
        help="Habitat-Web input: folder of rendered frames, FRAMES/<scene>/<episode_id>/{rgb,depth}/<step:05d>.*",
        show_default=False)] = None,
    hfov: Annotated[Optional[float], typer.Option(
        "--hfov", metavar="DEG",
        help="Camera horizontal field of view for the card and examples.png "
             "\\[default: the input's recorded camera, else 79].", show_default=False)] = None,
    camera_height: Annotated[Optional[float], typer.Option(
        "--camera-height", metavar="METRES",
        help="Camera height above the floor for the card and examples.png "
             "\\[default: the input's recorded camera, else 0.88].", show_default=False)] = None,
    examples: Annotated[int, typer.Option(help="Example pairs drawn in examples.png (0: no examples.png).")] = 8,
    progress: Annotated[Optional[bool], typer.Option(
        "--progress/--no-progress", help="Progress bar \\[default: when stderr is a terminal].", show_default=False)]
    = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the dataset card as JSON instead of a summary.")]
    = False,
) -> None:
    """Build (O_t, P_t+T) Where2Imagine pairs from trajectories.

    For each frame t with t+T inside its episode, the target is the pose of frame t+T in the frame of O_t.

    Target: dx right, dy forward (metres), dtheta heading change, + left (radians).

    Filters, counted in this order: horizon (t+T past the end), depth (mean normalised depth of O_t below --min-mean-depth), dtheta (|dtheta| above --max-dtheta, dtheta wrapped to +-180 degrees), displacement (target nearer than --min-displacement; off by default).

    Output: OUT/train and OUT/val (split by scene), OUT/card.json (options, counts, train target mean/std), target_distribution.png and examples.png.
    """
    with cli_errors():
        from imaginenav_data.pairs import BuildOptions, PairConfig, build_pair_dataset
        from imaginenav_data.trajectories import ReadOptions

        if not input.exists():
            raise UserError(f"{input}: no such file or folder")
        if habitat_frames is not None and not habitat_frames.is_dir():
            raise UserError(f"{habitat_frames}: --habitat-frames must be an existing folder")
        pair = PairConfig(
            horizon=horizon,
            min_mean_depth=min_mean_depth,
            depth_range=_parse_range(depth_range),
            max_dtheta_deg=max_dtheta,
            min_displacement_m=min_displacement,
            image_size=_parse_size(image_size),
        )
        options = BuildOptions(pair=pair, val_fraction=val_fraction, seed=seed, format=format.value, workers=workers,
                               skip_bad_episodes=skip_bad_episodes, overwrite=overwrite, examples=examples,
                               hfov_deg=hfov, camera_height_m=camera_height)
        read = ReadOptions(format=input_format.value, rgb_key=rgb_key, depth_key=depth_key, pose_key=pose_key,
                           pose_layout=None if pose_layout is None else pose_layout.value, depth_unit=depth_unit.value,
                           scene_key=scene_key, action_key=action_key,
                           habitat_frames=None if habitat_frames is None else str(habitat_frames))
        from imaginenav_data.trajectories import resolve_format

        fmt_in = resolve_format(input, input_format.value)
        lerobot_only = {"--rgb-key": rgb_key, "--depth-key": depth_key, "--pose-key": pose_key,
                        "--pose-layout": pose_layout, "--scene-key": scene_key, "--action-key": action_key}
        given = [k for k, v in lerobot_only.items() if v is not None]
        if given and fmt_in != "lerobot":
            raise UserError(f"{input}: {', '.join(given)} apply to LeRobot input, but this is {fmt_in} input")
        if habitat_frames is not None and fmt_in != "habitat_web":
            raise UserError(f"{input}: --habitat-frames applies to Habitat-Web input, but this is {fmt_in} input")
        card = build_pair_dataset(input, out, options, read, progress=progress)
    if json_out:
        typer.echo(json.dumps(card, indent=2))
        return
    c = card["counts"]
    typer.echo(f"wrote {out} ({card['format']}): {c['kept_total']} pairs "
               f"(train {c['kept']['train']}, val {c['kept']['val']}) from {c['frames_read']} frames of "
               f"{c['episodes_read']} episodes")
    typer.echo(f"  dropped: {c['dropped_horizon']} by horizon, {c['dropped_depth']} by depth, "
               f"{c['dropped_dtheta']} by |dtheta|"
               + (f", {c['dropped_displacement']} by displacement" if min_displacement > 0 else "")
               + (f"; skipped {c['episodes_skipped']} bad episodes" if c["episodes_skipped"] else ""))
    ts = card.get("target_stats") or {}
    if "mean" in ts:
        typer.echo("  train target mean " + ", ".join(f"{v:+.3f}" for v in ts["mean"])
                   + "  std " + ", ".join(f"{v:.3f}" for v in ts["std"]) + "  (dx m, dy m, dtheta rad)")
    tm = card["timing"]
    typer.echo(f"  {tm['pairs_per_s']:.0f} pairs/s in the build loop ({tm['seconds']:.1f} s; "
               f"{tm['total_seconds']:.1f} s with listing, plots and card)")


def bench_dataset(
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    episodes: Annotated[int, typer.Option(help="Synthetic episodes.")] = 40,
    frames: Annotated[int, typer.Option(help="Frames per episode.")] = 100,
    size: Annotated[int, typer.Option(help="Square image size.")] = 128,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Workers of the parallel build measurement.")] = 2,
    lerobot_episodes: Annotated[Optional[int], typer.Option(
        help="Episodes written through LeRobotDataset \\[default: --episodes]; 0 skips LeRobot.",
        show_default=False)] = None,
    keep: Annotated[Optional[Path], typer.Option(help="Keep the benchmark files in this folder.",
                                                 show_default=False)] = None,
) -> None:
    """Measure trajectory I/O and build-dataset speed on a synthetic trajectory set (never run in tests).

    Writes the set as parquet and as LeRobot (image mode) and reads both back; builds pairs parquet to parquet on 1 worker (as stored, and resized) and on -j workers, and LeRobot to parquet.
    """
    import sys

    with cli_errors():
        from imaginenav_data.bench import format_table, run_bench

        for name, value, low in (("--episodes", episodes, 1), ("--frames", frames, 12), ("--size", size, 8),
                                 ("-j/--workers", workers, 1), ("--lerobot-episodes", lerobot_episodes, 0)):
            if value is not None and value < low:
                why = " (the build uses horizon 11: an episode needs 12 frames to give a pair)" if name == "--frames" else ""
                raise UserError(f"{name} must be >= {low}, got {value}{why}")
        if keep is not None and keep.exists():
            raise FileExistsError(f"{keep}: already exists")
        res = run_bench(episodes=episodes, frames=frames, size=size, workers=workers,
                        lerobot_episodes=lerobot_episodes, workdir=keep,
                        log=lambda m: print(m, file=sys.stderr))
    if json_out:
        typer.echo(json.dumps(res))
    else:
        typer.echo(format_table(res))
