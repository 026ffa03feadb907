"""The ``imaginenav`` command line (typer): the app and every command, in one place.

The data and training commands live beside their code (``imaginenav_data/commands.py``,
``imaginenav_train/commands.py``: those packages import nothing of the simulator); the simulator,
agent, PointNav and evaluation commands live in this package (``sim``, ``agent``, ``memory``,
``pointnav``, ``evaluation``). Every command module imports heavy libraries only inside the command
body, so ``imaginenav --help`` stays fast. Installed as ``imaginenav_eval.cli.app`` (the ``imaginenav``
entry point); the repository's top-level ``cli.py`` only re-exports it.
"""

from __future__ import annotations

import typer

from imaginenav_data import commands as data_commands
from imaginenav_eval.cli import agent as _agent
from imaginenav_eval.cli import evaluation as _evaluation
from imaginenav_eval.cli import matcher as _matcher
from imaginenav_eval.cli import memory as _memory
from imaginenav_eval.cli import options as _options
from imaginenav_eval.cli import perception as _perception
from imaginenav_eval.cli import pointnav as _pointnav
from imaginenav_eval.cli import sim as _sim
from imaginenav_train import commands as train_commands

app = typer.Typer(
    help="ImagineNav++ toolkit: simulator, demonstrations, Where2Imagine datasets, training, evaluation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
sim_app = typer.Typer(help="The grid-mesh simulator: look at houses, write episode files.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks (speed is measured here, never in tests).", no_args_is_help=True)
train_app = typer.Typer(help="Train the Where2Imagine model, the PointNav policy, the perception segmenter and the "
                        "InsINav instance matcher.",
                        no_args_is_help=True)
eval_app = typer.Typer(help="Evaluate agents and baselines on episode sets; ablations; reports.", no_args_is_help=True,
                       cls=_options.TableHelpGroup)
memory_app = typer.Typer(help="Selective Foveation Memory tools (threshold calibration).", no_args_is_help=True)


def _version(value: bool) -> None:
    if value:
        from imaginenav_data import __version__

        typer.echo(f"imaginenav {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """ImagineNav++ toolkit: simulator, demonstrations, Where2Imagine datasets, training, evaluation."""


app.add_typer(sim_app, name="sim")
app.add_typer(bench_app, name="bench")
app.add_typer(train_app, name="train")
app.add_typer(memory_app, name="memory")
app.add_typer(eval_app, name="eval")

sim_app.command("show")(_sim.sim_show)
sim_app.command("episodes")(_sim.sim_episodes)
sim_app.command("export")(_sim.sim_export)
sim_app.command("render")(_sim.sim_render)
bench_app.command("sim")(_sim.bench_sim)
bench_app.command("demos")(_sim.bench_demos)
app.command("collect-demos")(_sim.collect_demos)
app.command("collect-frames")(_perception.collect_frames)
app.command("build-dataset", cls=data_commands.PlainHelpCommand)(data_commands.build_dataset)
app.command("inspect", cls=data_commands.PlainHelpCommand)(data_commands.inspect_input)
bench_app.command("dataset")(data_commands.bench_dataset)

# --- training (imaginenav_train/commands.py; PointNav: cli/pointnav.py) ---
train_app.command("where2imagine")(train_commands.train_where2imagine)
train_app.command("quantize")(train_commands.train_quantize)
bench_app.command("train")(train_commands.bench_train)
train_app.command("pointnav")(_pointnav.train_pointnav)
eval_app.command("pointnav")(_pointnav.eval_pointnav)
eval_app.command("label-ceiling")(_sim.eval_label_ceiling)

# --- learned perception (cli/perception.py) ---
train_app.command("perception")(_perception.train_perception)
eval_app.command("perception")(_perception.eval_perception)

# --- the InsINav instance matcher (cli/matcher.py) ---
app.command("collect-instances")(_matcher.collect_instances)
train_app.command("matcher")(_matcher.train_matcher)
eval_app.command("matcher")(_matcher.eval_matcher)

# --- agent and memory (cli/agent.py, cli/memory.py) ---
memory_app.command("calibrate")(_memory.memory_calibrate)
bench_app.command("agent")(_agent.bench_agent)

# --- evaluation (cli/evaluation.py) ---
eval_app.callback(invoke_without_command=True)(_evaluation.eval_run)  # `imaginenav eval --split ... --out RUN`
eval_app.command("compare")(_evaluation.eval_compare)
eval_app.command("merge")(_evaluation.eval_merge)
eval_app.command("ablation", cls=_options.TableHelpCommand)(_evaluation.eval_ablation)
bench_app.command("eval")(_evaluation.bench_eval)
app.command("quickstart")(_evaluation.quickstart)


def main() -> None:
    """Entry point: usage errors (unknown option, bad value) become one line, like every other error."""
    import sys

    try:  # recent typer vendors click as typer._click; older versions use click itself
        from typer._click.exceptions import UsageError
    except ImportError:
        from click.exceptions import UsageError
    try:
        from typer._click.exceptions import NoArgsIsHelpError
    except ImportError:
        try:
            from click.exceptions import NoArgsIsHelpError
        except ImportError:  # older click prints the help and exits by itself
            NoArgsIsHelpError = ()
    from typer import Abort

    try:
        rv = app(standalone_mode=False)
    except NoArgsIsHelpError:  # a group called bare: its help is already printed, nothing more to say
        raise SystemExit(2) from None
    except UsageError as exc:
        where = exc.ctx.command_path if exc.ctx is not None else "imaginenav"
        msg = " ".join(exc.format_message().split())
        print(f"imaginenav: error: {msg} (see '{where} --help')", file=sys.stderr)
        raise SystemExit(2) from None
    except Abort:
        print("imaginenav: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    if isinstance(rv, int) and rv:  # typer.Exit(code) without standalone mode returns the code
        raise SystemExit(rv)


if __name__ == "__main__":
    main()
