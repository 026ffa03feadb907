"""``imaginenav train where2imagine`` and ``imaginenav bench train`` (heavy imports inside the bodies)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_data.errors import UserError, cli_errors

_DEF = dict(epochs=6, batch_size=64, lr=2e-3, weight_decay=0.05, warmup_epochs=0.5, image_size=64, seed=0,
            augment=True, dtheta_head="mse")


def train_where2imagine(
    data: Annotated[Optional[Path], typer.Option(
        "--data", help="Pair dataset from build-dataset (parquet or LeRobot: train/, val/, card.json).",
        show_default=False)] = None,
    out: Annotated[Optional[Path], typer.Option(
        "--out", "-o", help="Run folder to create.", show_default=False)] = None,
    resume: Annotated[Optional[Path], typer.Option(
        "--resume", metavar="RUN", help="Continue an interrupted run (kill -9 included) from its last finished epoch; "
        "the run's own data and options are used.", show_default=False)] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace --out if it exists (after every input is checked).")] = False,
    epochs: Annotated[Optional[int], typer.Option(
        help=f"Epochs \\[default: {_DEF['epochs']}].", show_default=False)] = None,
    batch_size: Annotated[Optional[int], typer.Option(
        help=f"Global batch size (split over torchrun processes) \\[default: {_DEF['batch_size']}].",
        show_default=False)] = None,
    lr: Annotated[Optional[float], typer.Option(help=f"AdamW peak learning rate \\[default: {_DEF['lr']:g}].",
                                                show_default=False)] = None,
    weight_decay: Annotated[Optional[float], typer.Option(
        help=f"AdamW weight decay (conv/linear weights only) \\[default: {_DEF['weight_decay']:g}].",
        show_default=False)] = None,
    warmup: Annotated[Optional[float], typer.Option(
        "--warmup", metavar="EPOCHS", help=f"Linear warm-up length in epochs before the cosine decay "
        f"\\[default: {_DEF['warmup_epochs']:g}].", show_default=False)] = None,
    image_size: Annotated[Optional[int], typer.Option(
        help=f"Square network input size; stored images are resized (INTER_AREA) \\[default: {_DEF['image_size']}, "
             "chosen for CPUs; 128 = the pipeline's stored size].", show_default=False)] = None,
    workers: Annotated[Optional[int], typer.Option(
        help="DataLoader worker processes making batches \\[default: 0 on CPU (a batch costs a few % of a training "
             "step there, and workers would take the cores from it), 2 on CUDA/MPS].", show_default=False)] = None,
    seed: Annotated[Optional[int], typer.Option(help=f"Seed (Python, NumPy, torch, data order, augmentation) "
                                                     f"\\[default: {_DEF['seed']}].", show_default=False)] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda (AMP + channels-last) or mps.")] = "auto",
    init: Annotated[Optional[str], typer.Option(
        "--init", metavar="PATH", help="Start from local weights: a Where2Imagine run/checkpoint or a ResNet-18 "
        ".safetensors state dict (never downloaded).", show_default=False)] = None,
    augment: Annotated[Optional[bool], typer.Option(
        "--augment/--no-augment", help="Flip (negating dx, dtheta), small crops, colour jitter \\[default: on].",
        show_default=False)] = None,
    dtheta_head: Annotated[Optional[str], typer.Option(
        "--dtheta-head", metavar="mse|classes", help="How dtheta is learned: mse (the paper's regression of all "
        "three targets) or classes (one logit per distinct train dtheta value, e.g. the -30/0/+30 degree turns, "
        "with cross-entropy; dx, dy stay MSE) \\[default: mse].", show_default=False)] = None,
    amp: Annotated[bool, typer.Option("--amp/--no-amp", help="Mixed precision on CUDA (bf16, else fp16).")] = True,
    examples: Annotated[int, typer.Option(help="Validation images in val_waypoints.png.")] = 12,
    threads: Annotated[int, typer.Option(help="torch CPU threads (0 = torch's default).")] = 0,
    cache_mb: Annotated[float, typer.Option(
        "--cache-mb", metavar="MIB", help="Decoded images kept in memory (train, then val); images beyond it are "
        "decoded from PNG each time they are used (0 = none kept).")] = 2048,
) -> None:
    """Train the Where2Imagine ResNet-18 (from scratch) on (O_t, P_t+T) pairs.

    The run folder gets config.json, metrics.csv (per epoch: val MSE on standardised targets and MAE per
    component next to the predict-the-train-mean baseline, dtheta class accuracy next to the majority class's,
    and the mean predicted waypoint distance, which `eval --imagination uniform-w2i` uses), best/last
    checkpoints (safetensors + JSON), loss_curves.png, val_waypoints.png, card.json and state/ for --resume. Under
    `torchrun --nproc-per-node N` it trains with DistributedDataParallel.
    """
    with cli_errors():
        passive_omp_waits()
        from imaginenav_train.where2imagine import Where2ImagineTrainOptions, train

        given = dict(epochs=epochs, batch_size=batch_size, lr=lr, weight_decay=weight_decay, warmup_epochs=warmup,
                     image_size=image_size, seed=seed, augment=augment, dtheta_head=dtheta_head)
        if resume is not None:
            if out is not None:
                raise UserError("--out: not with --resume (the run folder is RUN)")
            if overwrite:
                raise UserError("--overwrite: not with --resume")
            clash = [k for k, v in given.items() if v is not None] + (["data"] if data is not None else []) \
                + (["init"] if init is not None else [])
            if clash:
                names = ", ".join("--" + ("warmup" if k == "warmup_epochs" else k.replace("_", "-")) for k in clash)
                raise UserError(f"{names}: fixed by the run being resumed ({resume}/config.json); "
                                f"only --workers, --device, --threads, --amp, --examples, --cache-mb may change")
            o = Where2ImagineTrainOptions(data="", out=str(resume), workers=workers, device=device, amp=amp,
                                          examples=examples, threads=threads, cache_mb=cache_mb)
            train(o, resume=True)
            return
        if data is None:
            raise UserError("--data: missing (the pair dataset to train on)")
        if out is None:
            raise UserError("--out: missing (the run folder to create)")
        opts = {k: (v if v is not None else _DEF[k]) for k, v in given.items()}
        o = Where2ImagineTrainOptions(data=str(data), out=str(out), workers=workers, device=device, init=init, amp=amp,
                                      examples=examples, threads=threads, cache_mb=cache_mb, **opts)
        train(o, overwrite=overwrite)


def train_quantize(
    run: Annotated[Path, typer.Argument(
        metavar="RUN", help="The float32 run (or checkpoint) to quantize: Where2Imagine, or a perception "
        "segmenter trained with --arch unet-r18.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="The int8 run folder to create.", show_default=False)],
    data: Annotated[Optional[Path], typer.Option(
        "--data", help="Dataset whose train images calibrate the activations (pairs for Where2Imagine, labelled "
        "frames for perception) \\[default: the run's own training data, from its config].",
        show_default=False)] = None,
    calibration_images: Annotated[int, typer.Option(
        "--calibration-images", help="Train images (a seeded sample) the activation ranges are calibrated on.")] = 256,
    val_images: Annotated[int, typer.Option(
        "--val-images", help="Validation images on which card.json compares int8 with float32 (0: none).")] = 512,
    seed: Annotated[int, typer.Option(help="Seed of the calibration sample.")] = 0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace --out if it exists.")] = False,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Progress bar.")] = True,
) -> None:
    """Quantize a Where2Imagine or perception (U-Net) run to int8 for the CPU (about 2x faster on one core).

    Static post-training quantization (PyTorch eager mode on torchvision's quantizable ResNet-18 layout, fbgemm x86
    kernels): per-channel int8 weights and int8 activations calibrated on the run's training images. Where2Imagine:
    the head stays float32, and --w2i takes the output wherever a Where2Imagine run goes. Perception (the ResNet-18
    U-Net of `train perception --arch unet-r18`; LR-ASPP has no int8 path): encoder and decoder in int8, and
    --perception takes the output wherever a segmenter goes. The output's config says precision int8, and card.json
    shows how far it is from the float32 model on the validation split. CPU only; the same command gives the same
    bytes.
    """
    with cli_errors():
        passive_omp_waits()
        import numpy as np

        from imaginenav_train.checkpoints import read_checkpoint_meta
        from imaginenav_train.quantize import quantize_perception, quantize_where2imagine

        kind = read_checkpoint_meta(run)[1]["kind"]
        if kind not in ("where2imagine", "perception"):
            from imaginenav_data.errors import UserError

            raise UserError(f"{run}: a {kind} checkpoint; train quantize takes a Where2Imagine or perception run")
        fn = quantize_perception if kind == "perception" else quantize_where2imagine
        card = fn(run, out, data=data, images=calibration_images, seed=seed, val_images=val_images,
                  overwrite=overwrite, progress=progress)
        cmp = card.get("compared_with_fp32")
        if cmp and kind == "perception":
            ms = cmp["network_ms_per_6_frames"]
            typer.echo(f"int8 vs float32 on {cmp['val_frames']} val frames: labels agree on "
                       f"{100 * cmp['label_agreement']:.1f} % of pixels; goal mIoU "
                       f"{100 * cmp['val_goal_miou_int8']:.1f} vs {100 * cmp['val_goal_miou_fp32']:.1f} %; "
                       f"network {ms['int8']:.1f} vs {ms['fp32']:.1f} ms per 6 frames")
        elif cmp:
            d = cmp["abs_diff_mean"]
            ms = cmp["backbone_ms_per_6_views"]
            typer.echo(f"int8 vs float32 on {cmp['val_images']} val images: waypoints differ by "
                       f"{100 * d['dx']:.1f} / {100 * d['dy']:.1f} cm (dx / dy) and {np.degrees(d['dtheta']):.2f} deg "
                       f"on average; val MAE dy {cmp['val_mae_int8']['dy']:.3f} m vs {cmp['val_mae_fp32']['dy']:.3f}; "
                       f"backbone {ms['int8']:.1f} vs {ms['fp32']:.1f} ms per 6 views")
        typer.echo(f"-> {out}")


def passive_omp_waits() -> None:
    """``OMP_WAIT_POLICY=PASSIVE`` (unless set) before torch loads OpenMP: idle intra-op threads sleep instead of
    spinning, which on a CPU that other jobs share made 2-thread training ~2x faster (measured here: a spinning
    thread holds a core the thread it waits for needs); on an idle CPU it costs a wake-up per parallel region.
    Too late, and so a no-op, once torch is imported (e.g. by an earlier stage in the same process)."""
    import os
    import sys

    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def bench_train(
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    data: Annotated[Path, typer.Option("--data", help="Pair dataset for the training measurements.")]
    = Path("out/where2imagine"),
    image_size: Annotated[int, typer.Option(help="Network input size (train where2imagine's default).")] = 64,
    batch_size: Annotated[int, typer.Option(help="Batch size (train where2imagine's default).")] = 64,
    steps: Annotated[int, typer.Option(help="Timed optimisation steps per path and round (after warm-up).")] = 10,
    rounds: Annotated[int, typer.Option(help="Rounds (each path's samples/s is the median over them); within a "
                                             "round the two paths alternate step by step.")] = 3,
    workers: Annotated[int, typer.Option(help="DataLoader workers of both paths (the quickstart's: 0).")] = 0,
    threads: Annotated[int, typer.Option(help="torch threads for training (the issue's reference: 2).")] = 2,
    cache_mb: Annotated[float, typer.Option("--cache-mb", metavar="MIB", help="The current path's image cache.")]
    = 2048,
    pointnav_data: Annotated[Optional[Path], typer.Option(
        help="PointNav trajectories for its loader measurement \\[default: in-memory only].",
        show_default=False)] = None,
    checkpoint: Annotated[Optional[Path], typer.Option(
        "--ckpt", help="Where2Imagine run for the panorama latency \\[default: a fresh model at --image-size].",
        show_default=False)] = None,
) -> None:
    """Training speed: Where2Imagine samples/s of the previous training path (per-pair PNG decode + augment in the
    loader, NCHW) and of the current one (image cache, batch augmentation, CPU layout, fused AdamW), interleaved step
    by step, their ratio and where a step's time goes (data, forward, backward, optimizer); the current model fed
    in-memory tensors; the loaders' own rates; the same for the PointNav policy; and the 6-view panorama inference
    latency on one core."""
    import sys

    with cli_errors():
        passive_omp_waits()
        from imaginenav_train.bench import format_table, run_bench

        for name, v, lo in (("--image-size", image_size, 16), ("--batch-size", batch_size, 1), ("--steps", steps, 1),
                            ("--rounds", rounds, 1), ("--workers", workers, 0), ("--threads", threads, 1),
                            ("--cache-mb", cache_mb, 0)):
            if v < lo:
                raise UserError(f"{name}: must be >= {lo}, got {v}")
        res = run_bench(data=data, image_size=image_size, batch_size=batch_size, steps=steps, rounds=rounds,
                        workers=workers, threads=threads, cache_mb=cache_mb, pointnav_data=pointnav_data,
                        checkpoint=checkpoint, log=lambda m: print(m, file=sys.stderr))
    typer.echo(json.dumps(res) if json_out else format_table(res))
