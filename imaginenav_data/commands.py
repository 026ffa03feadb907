"""CLI commands of the data side (``build-dataset``, ``bench dataset``). Heavy imports stay inside."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.core import TyperCommand

from imaginenav_data.errors import UserError, cli_errors


class PlainHelpCommand(TyperCommand):
    """A command whose ``--help`` is click's plain layout: every option name in full on its own
    line, the help text wrapped to the terminal (readable in 80 columns, unlike rich's table)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rich_markup_mode = None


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
    xyz_quat_zup = "xyz_quat_zup"


class YawUnit(str, Enum):
    rad = "rad"
    deg = "deg"


class Resample(str, Enum):
    none = "none"
    steps = "steps"


class Resize(str, Enum):
    stretch = "stretch"
    crop = "crop"
    pad = "pad"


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


def _parse_index(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        idx = tuple(int(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise UserError(f"--pose-index must be X,Y,YAW (xy_yaw) or START (quaternion layouts), got {text!r}") from None
    if any(i < 0 for i in idx) or len(idx) not in (1, 3):
        raise UserError(f"--pose-index must be X,Y,YAW (xy_yaw) or START (quaternion layouts), got {text!r}")
    return idx


def build_dataset(
    input: Annotated[Path, typer.Argument(
        metavar="INPUT",
        help="Trajectories: our parquet folder/file, a LeRobot dataset root "
             "(ours or foreign), or a Habitat-Web folder / *.json.gz.",
        show_default=False)],
    out: Annotated[Optional[Path], typer.Option(
        "--out", "-o", help="Output folder (train/, val/, card.json, plots); required unless --dry-run.",
        show_default=False)] = None,
    horizon: Annotated[int, typer.Option(help="T: the target is the pose T steps after O_t.")] = 11,
    resample: Annotated[Resample, typer.Option(
        help="How T counts: none = recorded frames (one per discrete action step, as in the paper); "
             "steps = keyframes, a new one each time the agent has moved >= --step-distance or turned "
             ">= --step-turn since the last (for continuous robot logs).")] = Resample.none,
    step_distance: Annotated[float, typer.Option(
        "--step-distance", metavar="METRES", help="--resample steps: distance that makes a new keyframe.")] = 0.25,
    step_turn: Annotated[float, typer.Option(
        "--step-turn", metavar="DEG", help="--resample steps: turn that makes a new keyframe.")] = 30.0,
    horizon_m: Annotated[Optional[float], typer.Option(
        "--horizon-m", metavar="METRES",
        help="Horizon in metres instead of --horizon: the target is the first frame at least this "
             "much path after O_t.", show_default=False)] = None,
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
    resize: Annotated[Resize, typer.Option(
        help="When --image-size changes the aspect ratio: stretch the frame (pixels stop being square; "
             "warned), crop its centre, or pad it with black.")] = Resize.stretch,
    with_target_image: Annotated[bool, typer.Option(
        "--with-target-image",
        help="Also store the image of O_t+T in each pair (column target_rgb; for novel-view models).")] = False,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="Print what would be built (keys, pose layout, camera, split, pair counts per "
                          "filter) and write nothing; same as 'imaginenav inspect'.")] = False,
    val_fraction: Annotated[float, typer.Option(
        help="Fraction of SCENES held out as val (no scene is in both splits).")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of the scene split and of the plotted samples.")] = 0,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes.")] = 1,
    skip_bad_episodes: Annotated[bool, typer.Option(
        "--skip-bad-episodes",
        help="Skip unreadable/invalid episodes (listed in the card) instead of failing.")] = False,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace OUT if it exists (once the new one is complete).")] = False,
    input_format: Annotated[InFormat, typer.Option(help="Input layout; auto-detected by default.")] = InFormat.auto,
    rgb_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: RGB camera feature.", show_default=False)] = None,
    depth_key: Annotated[Optional[str], typer.Option(help="LeRobot input: depth camera feature.", show_default=False)]
    = None,
    pose_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: pose/odometry state feature (default: ours, else observation.state).",
        show_default=False)] = None,
    pose_layout: Annotated[Optional[PoseLayout], typer.Option(
        help="LeRobot input: xy_yaw = x, y, yaw (floor frame, z up); habitat = x, y, z, qx, qy, qz, qw "
             "(Habitat, y up); xyz_quat_zup = x, y, z, qx, qy, qz, qw (z up, ROS REP-103) (default: our "
             "datasets' own layout, else a quaternion layout if the state is named x,y,z,qx,qy,qz,qw — z-up "
             "when its rotations are level only as z-up — else xy_yaw).", show_default=False)] = None,
    pose_index: Annotated[Optional[str], typer.Option(
        "--pose-index", metavar="I,J,K|I",
        help="LeRobot input: where the pose sits in the state: X,Y,YAW indices for xy_yaw (default: "
             "by the names x, y, yaw/theta/heading, else 0,1,2), the first index for the quaternion layouts.",
        show_default=False)] = None,
    yaw_unit: Annotated[YawUnit, typer.Option(help="LeRobot input, xy_yaw: unit of the yaw value.")] = YawUnit.rad,
    depth_unit: Annotated[DepthUnit, typer.Option(
        help="LeRobot input: unit of a depth feature that is not a declared depth map.")] = DepthUnit.m,
    scene_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: per-frame feature holding the scene id (default: our metadata, else the episode index).",
        show_default=False)] = None,
    action_key: Annotated[Optional[str], typer.Option(
        help="LeRobot input: discrete action feature (default: 'action' if it holds integer codes).",
        show_default=False)] = None,
    habitat_frames: Annotated[Optional[Path], typer.Option(
        help="Habitat-Web input: folder of rendered frames, FRAMES/<scene>/<episode_id>/{rgb,depth}/<step:05d>.*",
        show_default=False)] = None,
    hfov: Annotated[Optional[float], typer.Option(
        "--hfov", metavar="DEG",
        help="Camera horizontal field of view for the card and examples.png "
             "(default: the input's recorded camera, else 79).", show_default=False)] = None,
    camera_height: Annotated[Optional[float], typer.Option(
        "--camera-height", metavar="METRES",
        help="Camera height above the floor for the card and examples.png "
             "(default: the input's recorded camera, else 0.88).", show_default=False)] = None,
    examples: Annotated[int, typer.Option(help="Example pairs drawn in examples.png (0: no examples.png).")] = 8,
    progress: Annotated[Optional[bool], typer.Option(
        "--progress/--no-progress", help="Progress bar (default: when stderr is a terminal).", show_default=False)]
    = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the dataset card as JSON instead of a summary.")]
    = False,
) -> None:
    # the --help text: typer's rich help keeps line breaks, so each paragraph is one line
    ("Build (O_t, P_t+T) Where2Imagine pairs from trajectories.\n\n"
     "For each frame t with t+T inside its episode, the target is the pose of frame t+T in the frame of O_t. Target: "
     "dx right, dy forward (metres), dtheta heading change, + left (radians). For a continuous recording (a 10 Hz "
     "robot log) pass --resample steps or --horizon-m so that T keeps the paper's meaning (eleven 0.25 m / 30 deg "
     "steps).\n\n"
     "Filters, counted in this order: horizon (t+T past the end), depth (mean normalised depth of O_t below "
     "--min-mean-depth), dtheta (|dtheta| above --max-dtheta, dtheta wrapped to +-180 degrees), displacement (target "
     "nearer than --min-displacement; off by default).\n\n"
     "Output: OUT/train and OUT/val (split by scene), OUT/card.json (options, counts, train target mean/std), "
     "target_distribution.png and examples.png. Look first with --dry-run (or 'imaginenav inspect INPUT').")
    _run_build(**locals())


def _run_build(*, input, out, horizon, resample, step_distance, step_turn, horizon_m, min_mean_depth, depth_range,
               max_dtheta, min_displacement, format, image_size, resize, with_target_image, dry_run, val_fraction,
               seed, workers, skip_bad_episodes, overwrite, input_format, rgb_key, depth_key, pose_key, pose_layout,
               pose_index, yaw_unit, depth_unit, scene_key, action_key, habitat_frames, hfov, camera_height,
               examples, progress, json_out) -> None:
    import sys

    with cli_errors():
        from imaginenav_data.pair_rule import PairOptions
        from imaginenav_data.pairs import BuildOptions, build_pair_dataset
        from imaginenav_data.trajectories import ReadOptions

        if out is None and not dry_run:
            raise UserError("--out: missing option (the output folder; or pass --dry-run to look without writing)")
        if not input.exists():
            raise UserError(f"{input}: no such file or folder")
        if habitat_frames is not None and not habitat_frames.is_dir():
            raise UserError(f"{habitat_frames}: --habitat-frames must be an existing folder")
        pair = PairOptions(
            horizon=horizon,
            min_mean_depth=min_mean_depth,
            depth_range=_parse_range(depth_range),
            max_dtheta_deg=max_dtheta,
            min_displacement_m=min_displacement,
            image_size=_parse_size(image_size),
            resample=resample.value,
            step_distance_m=step_distance,
            step_turn_deg=step_turn,
            horizon_m=horizon_m,
            resize=resize.value,
            with_target_image=with_target_image,
        )
        options = BuildOptions(pair=pair, val_fraction=val_fraction, seed=seed, format=format.value, workers=workers,
                               skip_bad_episodes=skip_bad_episodes, overwrite=overwrite, examples=examples,
                               hfov_deg=hfov, camera_height_m=camera_height)
        read = ReadOptions(format=input_format.value, rgb_key=rgb_key, depth_key=depth_key, pose_key=pose_key,
                           pose_layout=None if pose_layout is None else pose_layout.value, depth_unit=depth_unit.value,
                           scene_key=scene_key, action_key=action_key, pose_index=_parse_index(pose_index),
                           yaw_unit=yaw_unit.value,
                           habitat_frames=None if habitat_frames is None else str(habitat_frames))
        from imaginenav_data.trajectories import resolve_format

        fmt_in = resolve_format(input, input_format.value)
        lerobot_only = {"--rgb-key": rgb_key, "--depth-key": depth_key, "--pose-key": pose_key,
                        "--pose-layout": pose_layout, "--pose-index": pose_index,
                        "--yaw-unit": None if yaw_unit == YawUnit.rad else yaw_unit,
                        "--scene-key": scene_key, "--action-key": action_key}
        given = [k for k, v in lerobot_only.items() if v is not None]
        if given and fmt_in != "lerobot":
            raise UserError(f"{input}: {', '.join(given)} apply to LeRobot input, but this is {fmt_in} input")
        if habitat_frames is not None and fmt_in != "habitat_web":
            raise UserError(f"{input}: --habitat-frames applies to Habitat-Web input, but this is {fmt_in} input")
        card = build_pair_dataset(input, out, options, read, progress=progress, dry_run=dry_run)
    if json_out:
        typer.echo(json.dumps(card, indent=2))
    elif dry_run:
        typer.echo(format_inspect(card))
    else:
        c = card["counts"]
        typer.echo(f"wrote {out} ({card['format']}): {c['kept_total']} pairs "
                   f"(train {c['kept']['train']}, val {c['kept']['val']}) from {c['frames_read']} frames of "
                   f"{c['episodes_read']} episodes")
        typer.echo("  dropped: " + _drops(card, show_displacement=min_displacement > 0)
                   + (f"; skipped {c['episodes_skipped']} bad episodes" if c["episodes_skipped"] else ""))
        ts = card.get("target_stats") or {}
        if "mean" in ts:
            typer.echo("  train target mean " + ", ".join(f"{v:+.3f}" for v in ts["mean"])
                       + "  std " + ", ".join(f"{v:.3f}" for v in ts["std"]) + "  (dx m, dy m, dtheta rad)")
        tm = card["timing"]
        typer.echo(f"  {tm['pairs_per_s']:.0f} pairs/s in the build loop ({tm['seconds']:.1f} s; "
                   f"{tm['total_seconds']:.1f} s with listing, plots and card)")
    for w in card.get("warnings") or []:
        print(f"imaginenav: warning: {w}", file=sys.stderr)


def _drops(card: dict, *, show_displacement: bool = True, counts: dict | None = None) -> str:
    c = counts if counts is not None else card["counts"]
    parts = []
    for f in card["filter_order"]:
        if f == "displacement" and not show_displacement:
            continue
        parts.append(f"{c['dropped_' + f]} by {'|dtheta|' if f == 'dtheta' else f}")
    return ", ".join(parts)


def format_inspect(card: dict) -> str:
    """The text of ``imaginenav inspect`` / ``build-dataset --dry-run`` from its report."""
    cfg, inp, c, cam = card["config"], card["input"], card["counts"], card["camera"]
    rule = cfg["pair_rule"]
    lines = [f"{inp['path']} ({inp['format']}): {inp['episodes']} episodes, {inp['frames']} frames, "
             f"{inp['scenes']} scenes"]
    k = inp.get("lerobot_keys")
    if k:
        lines.append(f"  keys: rgb {k['rgb']}, depth {k['depth']}"
                     + (" (depth map, metres)" if k["depth_is_map"] else f" (raw x {k['depth_scale']:g} -> m)")
                     + f", pose {k['pose']}, scene {k['scene'] or '(none: one scene per episode)'}"
                     + f", action {k['action'] or '(none: filled with STOP)'}")
        idx = ",".join(str(i) for i in k["pose_index"])
        lines.append(f"  pose layout: {k['pose_layout']} at {idx}"
                     + (f", yaw in {k['yaw_unit']}" if k["pose_layout"] == "xy_yaw" else "")
                     + f" ({k['layout_source']})")
    elif inp["format"] == "habitat_web":
        lines.append("  pose layout: Habitat agent_state (position, rotation; y up)")
    else:
        lines.append("  pose layout: imaginenav floor pose (x, y, yaw)")
    lines.append(f"  camera: HFOV {cam['hfov_deg']:g} deg ({cam['source']['hfov_deg']}), height "
                 f"{cam['height_m']:g} m ({cam['source']['height_m']})")
    for st in cam.get("stored") or []:
        lines.append(f"  stored images: {st['src_size']} -> {st['image_size']} ({st['resize']}), "
                     f"HFOV {st['hfov_deg']:g} deg across the stored width")
    if card.get("image_sizes"):
        lines.append(f"  image size of the pairs: {', '.join(card['image_sizes'])}")
    lines.append(f"  horizon: {rule['horizon_unit']}")
    sp = card["splits"]
    for s in ("train", "val"):
        sc = sp[s]["scenes"]
        lines.append(f"  {s}: {sp[s]['num_scenes']} scenes ({', '.join(sc[:6])}{', ...' if len(sc) > 6 else ''}), "
                     f"{sp[s]['episodes']} episodes, {sp[s]['pairs']} pairs")
    lines.append(f"  pairs: {c['kept_total']} of {c['frames_read']} frames; dropped " + _drops(card)
                 + f" (in this order, val fraction {cfg['val_fraction']:g}, seed {cfg['seed']})")
    if c.get("episodes_skipped"):
        lines.append(f"  skipped {c['episodes_skipped']} bad episodes")
    lines.append("nothing written (dry run)")
    return "\n".join(lines)


_INSPECT_DROPPED = {"out", "format", "dry_run", "overwrite", "workers", "examples", "with_target_image"}


def _make_inspect():
    """``imaginenav inspect INPUT``: ``build-dataset --dry-run`` with the options that matter for it."""
    import inspect as _inspect

    sig = _inspect.signature(build_dataset, eval_str=True)
    params = [p for name, p in sig.parameters.items() if name not in _INSPECT_DROPPED]

    def inspect_input(**kw) -> None:
        # the --help text: typer's rich help keeps line breaks, so each paragraph is one line
        ("Look at INPUT before a long build: resolved keys, pose layout, camera, scenes, the train/val split, "
         "warnings and how many pairs each filter would leave (nothing is written).\n\n"
         "Takes build-dataset's input, pair-rule and split options.")
        full = {name: p.default for name, p in sig.parameters.items()}
        full.update(kw)
        full.update(out=None, dry_run=True, format=OutFormat.parquet, overwrite=False, workers=1, examples=0,
                    with_target_image=False)
        _run_build(**full)

    inspect_input.__signature__ = sig.replace(parameters=params)
    inspect_input.__annotations__ = {p.name: p.annotation for p in params}
    return inspect_input


inspect_input = _make_inspect()


def bench_dataset(
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    episodes: Annotated[int, typer.Option(help="Synthetic episodes.")] = 40,
    frames: Annotated[int, typer.Option(help="Frames per episode.")] = 100,
    size: Annotated[int, typer.Option(help="Square image size.")] = 128,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Workers of the parallel build measurement.")] = 2,
    lerobot_episodes: Annotated[Optional[int], typer.Option(
        help="Episodes written through LeRobotDataset (default: --episodes); 0 skips LeRobot.",
        show_default=False)] = None,
    keep: Annotated[Optional[Path], typer.Option(help="Keep the benchmark files in this folder.",
                                                 show_default=False)] = None,
) -> None:
    # the --help text: typer's rich help keeps line breaks, so each paragraph is one line
    ("Measure trajectory I/O and build-dataset speed on a synthetic trajectory set (never run in tests).\n\n"
     "Writes the set as parquet and as LeRobot (image mode) and reads both back; builds pairs parquet to parquet on 1 "
     "worker (as stored, and resized) and on -j workers, and LeRobot to parquet.")
    import sys

    with cli_errors():
        from imaginenav_data.bench import format_table, run_bench

        for name, value, low in (("--episodes", episodes, 1), ("--frames", frames, 12), ("--size", size, 8),
                                 ("-j/--workers", workers, 1), ("--lerobot-episodes", lerobot_episodes, 0)):
            if value is not None and value < low:
                why = (" (the build uses horizon 11: an episode needs 12 frames to give a pair)"
                       if name == "--frames" else "")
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
