"""CLI commands of the agent (``bench agent``). Module-level imports stay light (typer only)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli.options import check_size, progress_flag


def bench_agent(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    cycles: Annotated[int, typer.Option("--cycles", help="Planning cycles to time (after one warm-up).")] = 20,
    episodes: Annotated[int, typer.Option("--episodes", help="Episodes for agent steps/s.")] = 1,
    episode_steps: Annotated[int, typer.Option("--episode-steps", help="Step limit of those episodes.")] = 200,
    seed: Annotated[int, typer.Option("--seed", help="House seed.")] = 0,
    w2i: Annotated[Optional[Path], typer.Option("--w2i", help="Where2Imagine checkpoint (default: a fresh ResNet-18, "
                                                "the same computation).")] = None,
    perception: Annotated[Optional[Path], typer.Option(
        "--perception", help="Perception checkpoint: also time the segmenter per step and per planning cycle in "
        "those episodes (learned detector + learned planner semantics).")] = None,
    memory: Annotated[bool, typer.Option(
        "--memory/--no-memory", help="Memory update latency at step 50 vs 500.")] = True,
    nvs: Annotated[bool, typer.Option("--nvs/--no-nvs", help="The NVS benchmark's per-option figures.")] = True,
    core: Annotated[Optional[int], typer.Option(
        "--core", help="Pin to this CPU core (default: the first allowed).")] = None,
    progress: Annotated[Optional[bool], typer.Option("--progress/--no-progress", help="Progress bar (default: when "
                                                     "stderr is a terminal).", show_default=False)] = None,
) -> None:
    # the --help text: typer's rich help keeps line breaks, so each paragraph is one line
    ("Measure the ImagineNav++ agent on one core.\n\n"
     "The agent's own planning cycle as eval builds it (feature cache included), per component (memory, detector, "
     "panorama, 6 Where2Imagine inferences, NVS warp and oracle, offline planner with the batched embeddings, "
     "controller; goal <= 100 ms), memory update latency at step 50 vs 500 (incremental vs global), and agent "
     "steps/s over whole episodes; with --perception, the segmenter's cost per step and per planning cycle. Wall and "
     "CPU milliseconds both: on a busy machine the CPU figure is the agent's own cost.")
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        for name, v in (("--cycles", cycles), ("--episodes", episodes), ("--episode-steps", episode_steps)):
            if v < 1:
                raise UserError(f"{name} {v}: must be at least 1")
        if seed < 0:
            raise UserError(f"--seed {seed}: house seeds are non-negative integers")
        check_size(size)
        if w2i is not None and not w2i.exists():
            raise UserError(f"--w2i {w2i}: no such checkpoint")
        if perception is not None:
            from imaginenav_eval.agent.perception import check_classes
            from imaginenav_eval.evaluation.run_config import check_checkpoint
            from imaginenav_train.checkpoints import read_checkpoint_meta

            check_checkpoint(str(perception), "perception", "--perception")
            check_classes(read_checkpoint_meta(perception, kind="perception")[1]["config"].get("classes"),
                          f"--perception {perception}")
        from imaginenav_eval.agent.agent_bench import run_agent_bench

        res = run_agent_bench(size=size, cycles=cycles, episodes=episodes, episode_steps=episode_steps, seed=seed,
                              w2i=None if w2i is None else str(w2i), core=core, memory=memory, nvs=nvs,
                              progress=progress_flag(progress),
                              perception=None if perception is None else str(perception))
        if as_json:
            typer.echo(json.dumps(res))
            return
        for k, v in res.items():
            if isinstance(v, float):
                v = f"{v:.3f}" if abs(v) < 10 else f"{v:,.1f}"
            typer.echo(f"{k:>36}: {v}")
