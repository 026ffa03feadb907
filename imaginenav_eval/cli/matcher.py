"""CLI commands of the InsINav instance matcher: ``collect-instances``, ``train matcher``, ``eval matcher``.

Module-level imports stay light (typer and the standard library) so ``imaginenav --help`` is fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli.options import PROGRESS as _PROGRESS
from imaginenav_eval.cli.options import progress_flag as _progress


def collect_instances(
    out: Annotated[Path, typer.Option("--out", help="Output instance-crops dataset folder (must not exist unless "
                                      "--overwrite).")],
    split: Annotated[str, typer.Option("--split", help="Split whose houses to use, in order (datasets/NAME.json "
                                       "or a path).")] = "grid-train",
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds instead of the split's: A..B "
                                                 "(inclusive), A, or A,B,C.")] = None,
    houses: Annotated[int, typer.Option("--houses", help="Houses to record (the first N of the split).")] = 200,
    views: Annotated[int, typer.Option("--views-per-instance", help="Views toward each instance (besides its goal "
                                       "image).")] = 8,
    size: Annotated[int, typer.Option("--size", help="Frame size in pixels (the agent's: 128).")] = 128,
    crop_size: Annotated[int, typer.Option("--crop-size", help="Crop width and height in pixels.")] = 64,
    min_pixels: Annotated[int, typer.Option("--min-pixels", help="An instance is cut from a frame when it has this "
                                            "many pixels at 128x128 (scaled) with a measured depth.")] = 30,
    margin: Annotated[float, typer.Option("--margin", help="The crop's box grows by this share of the instance's "
                                          "larger side on each side (context: the room around it; 0.5 trained "
                                          "the better matcher of docs/matcher.md, 0.15 the first).")] = 0.5,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the view poses.")] = 0,
    workers: Annotated[int, typer.Option("-j", "--workers",
                                         help="Worker processes (the output is identical for any -j).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """Record object-instance crops for the InsINav matcher: each ObjectNav-category instance's goal image and views.

    Every visible instance of an ObjectNav category is cut from its goal image (rendered as `sim episodes` renders InsINav goal images) and from views toward it (0.5-4 m, heading +-25 deg, mostly level); other instances in those views are cut too, so same-category look-alikes come with every instance. Written as OUT/crops.parquet (RGB + mask crops, house, instance id, category, source goal/view) with card.json and examples.png; the same command and seed give the same bytes. Format: docs/matcher.md.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.demonstrators.instances import InstanceOptions
        from imaginenav_eval.demonstrators.instances import collect_instances as run
        from imaginenav_eval.evaluation.splits import load_split, parse_seed_range

        if out.exists() and not out.is_dir():
            raise UserError(f"{out}: is a file, not a folder")
        if out.exists() and not overwrite:
            raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
        cfg = InstanceOptions(houses=houses, views_per_instance=views, size=size, crop_size=crop_size,
                              min_pixels=min_pixels, margin=margin, seed=seed)
        cfg.validate()
        if workers < 1:
            raise UserError(f"-j {workers}: must be at least 1")
        if seeds is not None:
            house_seeds = parse_seed_range(seeds)
            source = {"seeds": seeds}
        else:
            sp = load_split(split)
            sp.require_standard("collect-instances")
            if sp.name != "grid-train":
                print(f"imaginenav: warning: recording instances in {sp.name} houses; keep them out of training data "
                      "if you evaluate on that split", file=sys.stderr)
            house_seeds = sp.seeds
            source = {"split": sp.name}
        card = run(out, cfg, house_seeds, workers=workers, overwrite=overwrite, progress=_progress(progress),
                   source=source)
        typer.echo(f"{card['crops']} crops ({card['crops_by_source']['goal']} goal, {card['crops_by_source']['view']} "
                   f"view) of {card['instances']} instances in {card['houses']} houses, {card['crops_per_s']:.0f} "
                   f"crops/s -> {out}")


def train_matcher(
    data: Annotated[Optional[Path], typer.Option("--data", help="Instance-crops dataset (collect-instances).",
                                                 show_default=False)] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Run folder (must not exist unless --overwrite).",
                                                show_default=False)] = None,
    width: Annotated[int, typer.Option("--width", help="Channels of the first residual stage (then 2x, 4x, 8x).")] = 16,
    embedding_dim: Annotated[int, typer.Option("--embedding-dim", help="Embedding size.")] = 128,
    input_size: Annotated[int, typer.Option("--input-size", help="Square network input size (crops are "
                                            "area-resized).")] = 64,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Epochs (default 10; with --resume: the run's "
                                                  "own).", show_default=False)] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Crops per batch (whole same-category groups).")] = 64,
    temperature: Annotated[float, typer.Option("--temperature", help="Supervised contrastive temperature.")] = 0.1,
    lr: Annotated[float, typer.Option("--lr", help="Peak AdamW learning rate (warm-up, then cosine).")] = 2e-3,
    weight_decay: Annotated[float, typer.Option("--weight-decay", help="AdamW weight decay.")] = 1e-4,
    val_fraction: Annotated[float, typer.Option("--val-fraction", help="Share of houses held out for "
                                                "validation.")] = 0.1,
    augment: Annotated[bool, typer.Option("--augment/--no-augment", help="Flips, resized crops, brightness/contrast, "
                                          "mask erosion/dilation.")] = True,
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialisation, batches, augmentation and the house "
                                      "split.")] = 0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu, cuda or mps.")] = "auto",
    threads: Annotated[Optional[int], typer.Option("--threads", help="torch CPU threads (default: torch's).",
                                                   show_default=False)] = None,
    resume: Annotated[Optional[Path], typer.Option("--resume", help="Continue this interrupted run folder (its own "
                                                   "data and options).", show_default=False)] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """Train the InsINav instance matcher from scratch: a metric embedding of object crops (RGB + mask).

    Supervised contrastive loss over batches of whole same-category groups (the chairs of one house together: hard negatives). The run folder gets config.json, metrics.csv (per epoch: train loss; on held-out houses: AUC of the same instance's views against the other instances' of its category, recall at 2 % false alarms, top-1), best/last checkpoints (safetensors + JSON, kind matcher), loss_curves.png, val_matches.png, card.json and state/ for --resume.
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
            out = resume
        if out is None:
            raise UserError("--out: give the run folder to write")
        if resume is None:
            if data is None:
                raise UserError("--data: give the instance-crops dataset (imaginenav collect-instances)")
            if not data.exists():
                raise UserError(f"{data}: no such instance-crops dataset")
            from imaginenav_data.cards import check_output_not_input

            check_output_not_input(out, [data])
        if threads is not None and threads < 1:
            raise UserError(f"--threads {threads}: must be at least 1")
        from imaginenav_train.matcher import MatcherTrainOptions

        cfg = MatcherTrainOptions(width=width, embedding_dim=embedding_dim, input_size=input_size,
                                  epochs=epochs or MatcherTrainOptions.epochs, batch_size=batch_size,
                                  temperature=temperature, lr=lr, weight_decay=weight_decay, val_fraction=val_fraction,
                                  seed=seed, augment=augment)
        if resume is None:
            cfg.validate()
            from imaginenav_data.instances import read_crops_meta

            read_crops_meta(data)  # not an instance-crops dataset: one line, before anything runs
        import torch

        if threads is not None:
            torch.set_num_threads(threads)
        from imaginenav_train.matcher import finish_run
        from imaginenav_train.matcher import train_matcher as run_training

        cmd = {"command_line": " ".join(["imaginenav", *sys.argv[1:]])}
        res = run_training(str(data) if data is not None else None, out, cfg, device=device,
                           resume=resume is not None, overwrite=overwrite, progress=_progress(progress), command=cmd,
                           epochs_override=epochs if resume is not None else None, log=typer.echo)
        finish_run(res, log=typer.echo)


def eval_matcher(
    matcher: Annotated[Path, typer.Option("--matcher", help="Matcher run folder (best checkpoint) or .safetensors.")],
    perception: Annotated[Path, typer.Option("--perception", help="Perception segmenter (its object proposals and "
                                             "the goal image's category).")],
    split: Annotated[str, typer.Option("--split", help="Split whose InsINav episodes to use (unseen: "
                                       "grid-val).")] = "grid-val",
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="Houses by seed instead (5 InsINav episodes each), "
                                                 "e.g. grid-train houses the matcher was not trained on for "
                                                 "--tune.")] = None,
    views: Annotated[int, typer.Option("--views", help="Per episode: this many views toward the goal instance, "
                                       "toward another instance of its category, and at random poses.")] = 4,
    rule: Annotated[Optional[str], typer.Option("--matcher-rule", help="The rule to score: MIN_PIXELS,MIN_SIMILARITY"
                                                "[,CONFIRM] or a rule.json (default 30,0.75,2).")] = None,
    tune: Annotated[bool, typer.Option("--tune", help="Also choose the rule on these frames (highest recall with "
                                       "false alarms within the limits); writes rule.json for `eval "
                                       "--matcher-rule`.")] = False,
    max_distractor_fa: Annotated[float, typer.Option("--max-distractor-fa", help="--tune: same-category false alarms "
                                                     "allowed (share of frames).")] = 0.02,
    max_without_fa: Annotated[float, typer.Option("--max-without-fa",
                                                  help="--tune: other false alarms allowed.")] = 0.01,
    limit: Annotated[Optional[int], typer.Option("--limit", help="Only the first N episodes.")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the views and of the bootstrap.")] = 0,
    out: Annotated[Optional[Path], typer.Option("--out", help="Output folder (default: MATCHER/eval-SPLIT when "
                                                "MATCHER is a run folder).", show_default=False)] = None,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, mps or auto.")] = "cpu",
    threads: Annotated[int, typer.Option("--threads", help="torch CPU threads.")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
    progress: Annotated[Optional[bool], _PROGRESS] = None,
) -> None:
    """SIFT against the learned matcher on the same InsINav frames: recall, same-category and other false alarms.

    Per episode: the goal image, views toward the goal instance, toward a same-category look-alike and at random poses; classed by the simulator's instance map (scoring only). Writes summary.json (the card, 95 % bootstrap CIs over houses), summary.md, examples.png and, with --tune, rule.json.
    """  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.agent.matcher import match_rule_option, parse_match_rule
        from imaginenav_eval.evaluation.splits import parse_seed_range
        from imaginenav_train.checkpoints import read_checkpoint_meta

        if out is None:
            if not matcher.is_dir():
                raise UserError("--out: give the output folder (MATCHER is not a run folder)")
            out = matcher / f"eval-{'seeds' if seeds else Path(split).name.split('.')[0]}"
        if threads < 1:
            raise UserError(f"--threads {threads}: must be at least 1")
        if seed < 0:
            raise UserError(f"--seed {seed}: seeds are non-negative integers")
        if tune and rule is not None:
            raise UserError("--tune chooses the rule: give no --matcher-rule with it")
        for v, name in ((max_distractor_fa, "--max-distractor-fa"), (max_without_fa, "--max-without-fa")):
            if not 0.0 <= v <= 1.0:
                raise UserError(f"{name} {v}: must be in [0, 1]")
        read_checkpoint_meta(matcher, kind="matcher")  # the wrong kind: one line before anything runs
        where, meta = read_checkpoint_meta(perception, kind="perception")
        from imaginenav_eval.agent.perception import check_classes

        check_classes(meta["config"].get("classes"), f"--perception {perception}")
        parsed = parse_match_rule(match_rule_option(rule))
        import torch

        torch.set_num_threads(threads)
        from imaginenav_eval.evaluation.matcher import evaluate_matcher

        card = evaluate_matcher(matcher, perception, out, split=split, seeds=parse_seed_range(seeds) if seeds else None,
                                views=views, seed=seed, rule=parsed, device=device, overwrite=overwrite,
                                progress=_progress(progress), tune=tune, max_distractor_fa=max_distractor_fa,
                                max_without_fa=max_without_fa, limit=limit)

        def pct(v):
            return "n/a" if v is None else f"{100 * v:.1f} %"

        s, m = card["sift"], card["matcher"]
        typer.echo(f"{card['frames']} frames of {card['episodes']} InsINav episodes: recall sift {pct(s['recall'])}, "
                   f"matcher {pct(m['recall'])}; same-category false alarms sift {pct(s['distractor_false_alarms'])}, "
                   f"matcher {pct(m['distractor_false_alarms'])}; other false alarms sift "
                   f"{pct(s['without_false_alarms'])}, matcher {pct(m['without_false_alarms'])} -> {out}")
        if card.get("tuned_rule"):
            t = card["tuned_rule"]
            typer.echo(f"tuned matcher rule: >= {t['min_pixels_128']:g} px at 128x128, similarity >= "
                       f"{t['min_similarity']:g} -> {out}/rule.json (eval --matcher-rule)")
