"""CLI commands ``imaginenav train pointnav`` and ``imaginenav eval pointnav``.

Module-level imports stay light (typer and the standard library) so ``imaginenav --help`` is fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli import options as O
from imaginenav_eval.cli.options import PROGRESS as _PROGRESS
from imaginenav_eval.cli.options import progress_flag as _progress


def plot_curves(path, history: list[dict]) -> None:
    """Loss and accuracy curves of a PointNav run (train and held-out scenes)."""
    from imaginenav_train.plots import plot_class_curves

    plot_class_curves(history, path, held_out="held-out scenes",
                      right=[("train_accuracy", "train accuracy"), ("val_accuracy", "held-out accuracy"),
                             ("val_stop_recall", "held-out STOP recall")],
                      title="PointNav policy (behaviour cloning, teacher-forced)")


def train_pointnav(
    data: Annotated[Optional[list[Path]], typer.Option(
        "--data",
        help="PointNav trajectories (collect-demos --demonstrator shortest-path --task pointnav --noise P; eval "
             "pointnav --dagger-out). Repeat to train on several.")] = None,
    out: Annotated[Optional[Path], typer.Option(
        "--out", help="Run folder (must not exist unless --overwrite).")] = None,
    epochs: Annotated[Optional[int], typer.Option(
        "--epochs", help="Epochs over the training episodes (default 10; with --resume: the run's own).",
        show_default=False)] = None,
    batch_size: Annotated[int, typer.Option(
        "--batch-size", help="Episodes (sequences) per batch, over all processes.")] = 16,
    lr: Annotated[float, typer.Option("--lr", help="Peak AdamW learning rate (cosine schedule over epochs).")] = 1e-3,
    weight_decay: Annotated[float, typer.Option("--weight-decay", help="AdamW weight decay.")] = 1e-4,
    bptt: Annotated[int, typer.Option("--bptt", help="Truncated back-propagation window (steps).")] = 32,
    depth_size: Annotated[int, typer.Option(
        "--depth-size", help="Depth input size (pixels; depth is area-downscaled).")] = 64,
    hidden: Annotated[int, typer.Option("--hidden", help="GRU state size.")] = 128,
    channels: Annotated[str, typer.Option(
        "--channels", metavar="C1,C2,...", help="Channels of the depth encoder's stride-2 convolutions (a wider "
        "encoder: e.g. 16,32,64,64).")] = "8,16,32,32",
    feature_dim: Annotated[int, typer.Option("--feature-dim", help="Size of the depth feature fed to the GRU.")] = 128,
    val_fraction: Annotated[float, typer.Option(
        "--val-fraction", help="Fraction of scenes held out for teacher-forced validation.")] = 0.05,
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialisation, data order and augmentation.")] = 0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu, cuda or mps.")] = "auto",
    workers: Annotated[int, typer.Option(
        "--workers", "-j", help="Processes that read and preprocess the trajectories.")] = 1,
    threads: Annotated[Optional[int], typer.Option(
        "--threads", help="torch CPU threads (default: torch's; 1 is fastest on a busy 2-core machine).",
        show_default=False)] = None,
    eval_episodes: Annotated[int, typer.Option(
        "--eval-episodes",
        help="After training: closed-loop episodes in grid-val houses for eval_map.png (0: skip).")] = 12,
    init: Annotated[Optional[Path], typer.Option(
        "--init",
        help="Start from this PointNav checkpoint (run folder or .safetensors; same architecture), e.g. for a DAgger "
             "round.")] = None,
    resume: Annotated[Optional[Path], typer.Option(
        "--resume",
        help="Continue this interrupted run folder (same options; the result equals an uninterrupted run).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    # the --help text: typer's rich help keeps line breaks, so each paragraph is one line
    ("Train the PointNav policy by behaviour cloning (depth + GPS+compass goal + previous action -> CNN + GRU -> "
     "action).\n\n"
     "Writes the run folder: config.json, metrics.csv, best/last checkpoints (safetensors + JSON), loss_curves.png, "
     "eval_map.png (closed-loop episodes in unseen grid-val houses) and card.json. Works under torchrun "
     "--nproc-per-node N (DDP).")
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        if resume is not None:
            if out is not None and Path(out).resolve() != Path(resume).resolve():
                raise UserError(f"--out {out}: --resume continues {resume}; give one of them (or the same folder)")
            if overwrite:
                raise UserError("--overwrite and --resume exclude each other")
            out = resume
        if out is None:
            raise UserError("--out: give the run folder to write")
        if resume is None and not data:
            raise UserError("--data: give the PointNav trajectory dataset")
        for d in data or []:
            if not d.exists():
                raise UserError(f"{d}: no such file or folder")
        if workers < 1:
            raise UserError(f"--workers {workers}: must be at least 1")
        if eval_episodes < 0:
            raise UserError(f"--eval-episodes {eval_episodes}: must be >= 0")
        if threads is not None and threads < 1:
            raise UserError(f"--threads {threads}: must be at least 1")
        from imaginenav_data.cards import check_output_not_input

        check_output_not_input(out, list(data or []))
        if init is not None and resume is None and not init.exists():
            raise UserError(f"--init {init}: no such checkpoint")
        try:
            chans = tuple(int(c) for c in channels.split(","))
        except ValueError:
            chans = ()
        if not chans or any(c < 1 for c in chans):
            raise UserError(f"--channels {channels!r}: give positive integers separated by commas, e.g. 8,16,32,32")
        if feature_dim < 1:
            raise UserError(f"--feature-dim {feature_dim}: must be at least 1")
        import torch

        if threads is not None:
            torch.set_num_threads(threads)
        from imaginenav_train.pointnav import PointNavTrainOptions
        from imaginenav_train.pointnav import train_pointnav as run_training

        cfg = PointNavTrainOptions(epochs=epochs or PointNavTrainOptions.epochs, batch_size=batch_size, lr=lr,
                          weight_decay=weight_decay, bptt=bptt, depth_size=depth_size, hidden=hidden,
                          channels=chans, feature_dim=feature_dim, val_fraction=val_fraction, seed=seed,
                          init=str(init) if init is not None else None)
        cmd = {"command_line": " ".join(["imaginenav", *sys.argv[1:]])}
        res = run_training(list(data) if data else None, out, cfg, device=device, workers=workers,
                           resume=resume is not None, overwrite=overwrite, progress=_progress(progress), command=cmd,
                           epochs_override=epochs if resume is not None else None, log=typer.echo)
        finish_run(res, eval_episodes=eval_episodes, progress=_progress(progress), log=typer.echo)


def finish_run(res: dict, *, eval_episodes: int, progress: bool, log=print) -> dict:
    """After the last epoch (main rank): curves, a closed-loop eval map, the card; marks the run complete."""
    from imaginenav_data.cards import make_card
    from imaginenav_train import runs

    run, config, history = res["run_dir"], res["config"], res["history"]
    if not runs.is_main():
        runs.ddp_cleanup()
        return {}
    files = ["config.json", "metrics.csv", "best.safetensors", "best.json", "last.safetensors", "last.json"]
    plot_curves(run.path / "loss_curves.png", history)
    files.append("loss_curves.png")
    quick = None
    if eval_episodes > 0:
        quick = quick_eval(run.path, eval_episodes, progress=progress)
        files += ["eval_map.png", "eval_episodes.csv"]
    final = history[-1]
    card = make_card("pointnav-run", config=config.get("train", {}), data=config.get("data"),
                     data_summary=config.get("data_summary"), sensors=config.get("sensors"),
                     class_weights=config.get("class_weights"), final_epoch=final,
                     best_score=res["best_score"], seconds_this_process=res["seconds"],
                     quick_eval=quick, files=files + ["card.json"])
    run.finish(config, card)
    runs.ddp_cleanup()
    line = (f"pointnav: {len(history)} epochs, train loss {final['train_loss']:.4f}, val loss {final['val_loss']:.4f}, "
            f"val acc {final['val_accuracy']:.3f}")
    if quick:
        line += f"; quick eval ({quick['episodes']} grid-val episodes): {quick['headline']}"
    log(f"{line} -> {run.path}")
    return card


def quick_eval(run_path: Path, n: int, progress: bool = False) -> dict:
    """A few closed-loop grid-val episodes for the run folder's eval map (the full eval is `eval pointnav`)."""
    from imaginenav_eval.evaluation.pointnav import (
        headline,
        pointnav_episodes,
        run_episodes,
        summarise,
        trajectory_map,
        write_results,
    )
    from imaginenav_train.pointnav import PointNavRunner

    runner = PointNavRunner.from_checkpoint(run_path)
    eps, source = pointnav_episodes("grid-val", None, per_scene=1, limit=n)
    results = run_episodes(runner, eps, progress=progress)
    summary = summarise(results)
    write_results(run_path, results, summary)
    (run_path / "episodes.csv").rename(run_path / "eval_episodes.csv")
    # the eval map: failures first, then successes
    trajectory_map(run_path / "eval_map.png", sorted(results, key=lambda r: r["outcome"] == "success"))
    fp = run_path / "failures.png"
    if fp.exists():
        fp.unlink()
    return {"episodes": len(results), "source": source, "headline": headline(summary),
            "success": summary["aggregate"]["success"]["mean"], "spl": summary["aggregate"]["spl"]["mean"],
            "outcomes": {k: v["episodes"] for k, v in summary["outcomes"].items()}}


@O.noise_flags()
def eval_pointnav(
    ckpt: Annotated[Path, typer.Option("--ckpt", help="PointNav run folder (best checkpoint) or .safetensors file.")],
    split: Annotated[str, typer.Option(
        "--split", help="Split whose houses to use (grid-val, grid-test, or a path).")] = "grid-val",
    episodes_file: Annotated[Optional[Path], typer.Option(
        "--episodes-file", help="Play the pointnav episodes of this file instead of sampling.")] = None,
    per_scene: Annotated[int, typer.Option(
        "--per-scene", help="Point-goal episodes sampled per house (split's episode seed).")] = 10,
    seeds: Annotated[Optional[str], typer.Option(
        "--seeds", help="Only these houses of the split: A..B (inclusive), A, or A,B,C.")] = None,
    dagger_out: Annotated[Optional[Path], typer.Option(
        "--dagger-out",
        help="With --split grid-train: record the rollouts with the shortest-path expert's labels (DAgger data for "
             "train pointnav --data).")] = None,
    episodes: Annotated[Optional[int], typer.Option(
        "--episodes", "-n", help="Only the first N episodes.", show_default=False)] = None,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step limit per episode.")] = 500,
    out: Annotated[Optional[Path], typer.Option(
        "--out", help="Output folder (default: CKPT/eval-SPLIT when CKPT is a run folder).",
        show_default=False)] = None,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, mps or auto.")] = "cpu",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the bootstrap confidence intervals and of the "
                                      "simulator noise.")] = 0,
    threads: Annotated[int, typer.Option(
        "--threads", help="torch CPU threads (one step at a time gains nothing from more).")] = 1,
    workers: Annotated[int, typer.Option(
        "--workers", "-j", help="Processes playing episodes (one torch thread each); the results and any "
        "--dagger-out data are the same as with one, in the same order.")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
    noise_args=None,
) -> None:
    # the --help text: typer's rich help keeps line breaks, so each paragraph is one line
    ("Run a PointNav policy on point-goal episodes (1-8 m) in unseen houses: SR and SPL with bootstrap CIs.\n\n"
     "Writes summary.json (the card: metrics with 95 % CIs, failure breakdown - early stops, stuck on collisions, "
     "loops, timeouts - and results by start bearing and distance), episodes.csv and failures.png (top-down maps of "
     "failures).")
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        if out is None:
            if not ckpt.is_dir():
                raise UserError("--out: give the output folder (CKPT is not a run folder)")
            out = ckpt / f"eval-{Path(str(episodes_file or split)).name.split('.')[0]}"
        if seed < 0:
            raise UserError(f"--seed {seed}: must be non-negative")
        if threads < 1:
            raise UserError(f"--threads {threads}: must be at least 1")
        if workers < 1:
            raise UserError(f"--workers {workers}: must be at least 1")
        noise = noise_args.build()
        import torch

        torch.set_num_threads(threads)
        from imaginenav_eval.evaluation.pointnav import evaluate_pointnav
        from imaginenav_eval.evaluation.splits import parse_seed_range
        from imaginenav_train.runs import resolve_device

        dev = resolve_device(device)
        card = evaluate_pointnav(ckpt, out, split=split, episodes_file=episodes_file, per_scene=per_scene,
                                 limit=episodes, max_steps=max_steps, seed=seed, device=str(dev),
                                 overwrite=overwrite, progress=_progress(progress),
                                 seeds=parse_seed_range(seeds) if seeds is not None else None, dagger_out=dagger_out,
                                 workers=workers, noise=noise)
        typer.echo(f"pointnav ({card['sensors']}): {card['headline']} -> {out}")
