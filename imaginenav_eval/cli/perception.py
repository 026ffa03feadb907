"""CLI commands of the learned perception: ``collect-frames``, ``train perception``, ``eval perception``.

Module-level imports stay light (typer and the standard library) so ``imaginenav --help`` is fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli.options import PROGRESS as _PROGRESS
from imaginenav_eval.cli.options import progress_flag as _progress


def collect_frames(
    out: Annotated[Path, typer.Option("--out", help="Output frames dataset folder (must not exist unless "
                                      "--overwrite).")],
    split: Annotated[str, typer.Option("--split", help="Split whose houses to use, in order (datasets/NAME.json "
                                       "or a path).")] = "grid-train",
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds instead of the split's: A..B "
                                                 "(inclusive), A, or A,B,C.")] = None,
    frames: Annotated[int, typer.Option("--frames", "-n", help="Frames to record.")] = 1000,
    per_house: Annotated[int, typer.Option("--frames-per-house", help="Frames per house (houses are taken in "
                                           "order until -n are recorded).")] = 25,
    size: Annotated[int, typer.Option("--size", help="Image width and height in pixels (the agent's: 128).")] = 128,
    warp_fraction: Annotated[float, typer.Option("--warp-fraction", help="Share of warp-NVS imagined views (with "
                                                 "their holes, labelled ignore).")] = 0.2,
    demo_fraction: Annotated[float, typer.Option("--demo-fraction", help="Share of poses along human-like "
                                                 "demonstration paths (the rest: random navigable poses, "
                                                 "headings and pitches).")] = 0.4,
    seed: Annotated[int, typer.Option("--seed", help="Seed of poses, demonstrations and waypoints.")] = 0,
    workers: Annotated[int, typer.Option("-j", "--workers",
                                         help="Worker processes (the output is identical for any -j).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """Record labelled frames for the perception segmenter: RGB, depth, class and instance maps.

    Frames at random navigable poses (headings, pitches), along human-like demonstration paths, and warp-NVS imagined views with their holes. Classes: background, the 6 ObjectNav categories, 8 distractor categories, floor, wall, ceiling. Written as OUT/frames.parquet with card.json and examples.png; the same command and seed give the same frames.parquet bytes. Format: docs/perception.md.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.demonstrators.frames import FrameOptions
        from imaginenav_eval.demonstrators.frames import collect_frames as run
        from imaginenav_eval.evaluation.splits import load_split, parse_seed_range

        if out.exists() and not out.is_dir():
            raise UserError(f"{out}: is a file, not a folder")
        if out.exists() and not overwrite:
            raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
        cfg = FrameOptions(frames=frames, frames_per_house=per_house, size=size, warp_fraction=warp_fraction,
                           demo_fraction=demo_fraction, seed=seed)
        cfg.validate()
        if workers < 1:
            raise UserError(f"-j {workers}: must be at least 1")
        if seeds is not None:
            house_seeds = parse_seed_range(seeds)
            source = {"seeds": seeds}
        else:
            sp = load_split(split)
            sp.require_standard("collect-frames")
            if sp.name != "grid-train":
                print(f"imaginenav: warning: recording frames in {sp.name} houses; keep them out of training data "
                      "if you evaluate on that split", file=sys.stderr)
            house_seeds = sp.seeds
            source = {"split": sp.name}
        card = run(out, cfg, house_seeds, workers=workers, overwrite=overwrite, progress=_progress(progress),
                   source=source)
        by = ", ".join(f"{v} {k}" for k, v in card["frames_by_source"].items())
        typer.echo(f"{card['frames']} frames ({by}) from {card['houses']} houses, {card['frames_per_s']:.1f} "
                   f"frames/s -> {out}")


def train_perception(
    data: Annotated[Optional[Path], typer.Option("--data", help="Labelled frames dataset (collect-frames).",
                                                 show_default=False)] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Run folder (must not exist unless --overwrite).",
                                                show_default=False)] = None,
    arch: Annotated[str, typer.Option("--arch", help="lraspp (LR-ASPP MobileNetV3-Large) or unet-r18 (ResNet-18 "
                                      "U-Net); both from scratch.")] = "lraspp",
    inputs: Annotated[str, typer.Option("--inputs", help="rgb, or rgbd (depth as a fourth channel).")] = "rgb",
    input_size: Annotated[int, typer.Option("--input-size", help="Square network input size (frames are "
                                            "area-resized).")] = 64,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Epochs (default 10; with --resume: the run's "
                                                  "own).", show_default=False)] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per batch.")] = 16,
    lr: Annotated[float, typer.Option("--lr", help="Peak AdamW learning rate (warm-up, then cosine).")] = 2e-3,
    weight_decay: Annotated[float, typer.Option("--weight-decay", help="AdamW weight decay.")] = 1e-4,
    val_fraction: Annotated[float, typer.Option("--val-fraction", help="Share of houses held out for "
                                                "validation.")] = 0.1,
    class_weights: Annotated[str, typer.Option("--class-weights", help="sqrt (inverse square root of the class "
                                               "frequency, clipped) or none.")] = "sqrt",
    augment: Annotated[bool, typer.Option("--augment/--no-augment", help="Flips and brightness/contrast "
                                          "jitter.")] = True,
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialisation, data order, augmentation and the "
                                      "house split.")] = 0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu, cuda or mps.")] = "auto",
    threads: Annotated[Optional[int], typer.Option("--threads", help="torch CPU threads (default: torch's).",
                                                   show_default=False)] = None,
    init: Annotated[Optional[Path], typer.Option("--init", help="Start from this float32 perception checkpoint's "
                                                 "weights (the same --arch, --inputs and classes; another "
                                                 "--input-size is fine: fine-tune a 64 px run at 96) instead of "
                                                 "from scratch.", show_default=False)] = None,
    resume: Annotated[Optional[Path], typer.Option("--resume", help="Continue this interrupted run folder (its own "
                                                   "data and options).", show_default=False)] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """Train the perception segmenter from scratch (or from --init) on labelled frames (per-pixel classes).

    The run folder gets config.json, metrics.csv (per epoch: train and val loss, val per-class IoU and the mean IoU over the 6 ObjectNav categories, val houses held out), best/last checkpoints (safetensors + JSON, kind perception), loss_curves.png, val_examples.png (image | truth | prediction), card.json and state/ for --resume.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        if resume is not None:
            if out is not None and Path(out).resolve() != Path(resume).resolve():
                raise UserError(f"--out {out}: --resume continues {resume}; give one of them (or the same folder)")
            if overwrite:
                raise UserError("--overwrite and --resume exclude each other")
            if data is not None:
                raise UserError(f"--data: fixed by the run being resumed ({resume}/config.json)")
            if init is not None:
                raise UserError(f"--init: fixed by the run being resumed ({resume}/config.json)")
            out = resume
        if out is None:
            raise UserError("--out: give the run folder to write")
        if resume is None:
            if data is None:
                raise UserError("--data: give the labelled frames dataset (imaginenav collect-frames)")
            if not data.exists():
                raise UserError(f"{data}: no such frames dataset")
            from imaginenav_data.cards import check_output_not_input

            check_output_not_input(out, [data])
        if threads is not None and threads < 1:
            raise UserError(f"--threads {threads}: must be at least 1")
        from imaginenav_train.perception import PerceptionTrainOptions

        cfg = PerceptionTrainOptions(arch=arch, inputs=inputs, input_size=input_size,
                                     epochs=epochs or PerceptionTrainOptions.epochs, batch_size=batch_size, lr=lr,
                                     weight_decay=weight_decay, val_fraction=val_fraction, seed=seed,
                                     class_weighting=class_weights, augment=augment,
                                     init=str(init) if init is not None else None)
        if resume is None:
            cfg.validate()
            from imaginenav_data.frames import read_frames_meta

            read_frames_meta(data)  # a dataset without label maps or class list: one line, before anything runs
        import torch

        if threads is not None:
            torch.set_num_threads(threads)
        from imaginenav_train.perception import finish_run
        from imaginenav_train.perception import train_perception as run_training

        cmd = {"command_line": " ".join(["imaginenav", *sys.argv[1:]])}
        res = run_training(str(data) if data is not None else None, out, cfg, device=device,
                           resume=resume is not None, overwrite=overwrite, progress=_progress(progress), command=cmd,
                           epochs_override=epochs if resume is not None else None, log=typer.echo)
        finish_run(res, log=typer.echo)


def eval_perception(
    ckpt: Annotated[Path, typer.Option("--ckpt", help="Perception run folder (best checkpoint) or .safetensors "
                                       "file.")],
    split: Annotated[str, typer.Option("--split", help="Split whose houses to record frames in (unseen: "
                                       "grid-val).")] = "grid-val",
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="Only these houses of the split: A..B (inclusive), "
                                                 "A, or A,B,C.")] = None,
    frames: Annotated[int, typer.Option("--frames", "-n", help="Frames to record and segment.")] = 500,
    per_house: Annotated[int, typer.Option("--frames-per-house", help="Frames per house.")] = 25,
    size: Annotated[int, typer.Option("--size", help="Frame size in pixels (the agent's: 128).")] = 128,
    warp_fraction: Annotated[float, typer.Option("--warp-fraction", help="Share of warp-NVS imagined views.")] = 0.2,
    demo_fraction: Annotated[float, typer.Option("--demo-fraction", help="Share of demonstration-path "
                                                 "poses.")] = 0.4,
    min_pixels: Annotated[Optional[int], typer.Option("--min-pixels", help="Detector: predicted pixels needed "
                                                      "(default: the semantic detector's 50 at 128x128, scaled "
                                                      "with the image area).", show_default=False)] = None,
    min_confidence: Annotated[float, typer.Option("--min-confidence", help="Detector: mean softmax probability "
                                                  "of those pixels.")] = 0.5,
    tune: Annotated[bool, typer.Option("--tune", help="Also choose the learned detector's rule (pixels, confidence) "
                                       "on these frames: highest recall with false alarms <= --max-false-alarms; "
                                       "writes rule.json for `eval --perception-rule`. Use --split "
                                       "grid-train.")] = False,
    max_false_alarms: Annotated[float, typer.Option("--max-false-alarms", help="--tune: the false-alarm rate "
                                                    "allowed (share of frames without the category in view; the "
                                                    "agent sees ~300 frames an episode).")] = 0.005,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the frames and of the bootstrap.")] = 0,
    out: Annotated[Optional[Path], typer.Option("--out", help="Output folder (default: CKPT/eval-SPLIT when CKPT "
                                                "is a run folder).", show_default=False)] = None,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, mps or auto.")] = "cpu",
    threads: Annotated[int, typer.Option("--threads", help="torch CPU threads.")] = 1,
    workers: Annotated[int, typer.Option("-j", "--workers", help="Processes recording frames.")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """Evaluate a perception segmenter on fresh frames of unseen houses: per-class IoU, goal mean IoU, detector.

    Records the frames in memory (the collect-frames recorder, seeded), segments them and writes summary.json (the card: per-class IoU, mean IoU over the 6 ObjectNav categories, the frame-level detector's precision, recall and false-alarm rate, 95 % bootstrap CIs over houses), summary.md, confusion.png and examples.png (image | truth | prediction).
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.evaluation.splits import parse_seed_range

        if out is None:
            if not ckpt.is_dir():
                raise UserError("--out: give the output folder (CKPT is not a run folder)")
            out = ckpt / f"eval-{Path(split).name.split('.')[0]}"
        if threads < 1:
            raise UserError(f"--threads {threads}: must be at least 1")
        if workers < 1:
            raise UserError(f"-j {workers}: must be at least 1")
        if seed < 0:
            raise UserError(f"--seed {seed}: seeds are non-negative integers")
        from imaginenav_train.checkpoints import read_checkpoint_meta

        read_checkpoint_meta(ckpt, kind="perception")  # the wrong kind: one line before anything runs
        if tune and (min_pixels is not None or min_confidence != 0.5):
            raise UserError("--tune chooses --min-pixels and --min-confidence: give neither with it")
        if tune and Path(split).name.split(".")[0] != "grid-train":
            print(f"imaginenav: warning: --tune on {split}: choose the rule on grid-train frames and evaluate it "
                  "on other houses", file=sys.stderr)
        import torch

        torch.set_num_threads(threads)
        from imaginenav_eval.evaluation.perception import evaluate_perception
        from imaginenav_train.runs import resolve_device

        dev = resolve_device(device)
        card = evaluate_perception(ckpt, out, split=split, seeds=parse_seed_range(seeds) if seeds else None,
                                   frames=frames, frames_per_house=per_house, size=size, warp_fraction=warp_fraction,
                                   demo_fraction=demo_fraction, seed=seed, min_pixels=min_pixels,
                                   min_confidence=min_confidence, device=str(dev), workers=workers,
                                   overwrite=overwrite, progress=_progress(progress), tune=tune,
                                   max_false_alarms=max_false_alarms)
        d = card["detector"]

        def pct(v):
            return "n/a" if v is None else f"{100 * v:.1f} %"

        typer.echo(f"perception on {card['split']} ({card['frames']} frames, {card['houses']} houses): goal mean IoU "
                   f"{pct(card['goal_miou'])}, detector precision {pct(d['precision'])}, recall {pct(d['recall'])}, "
                   f"false alarms {pct(d['false_alarm_rate'])} -> {out}")
        if card.get("tuned_rule"):
            t = card["tuned_rule"]
            typer.echo(f"tuned detector rule: >= {t['min_pixels_128']:g} pixels at 128x128, mean softmax >= "
                       f"{t['min_confidence']:g} -> {out}/rule.json (eval --perception-rule)")
