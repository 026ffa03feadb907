"""Helpers the CLI tests share (``tests/`` is on ``sys.path`` under pytest): run a command in process,
read a run folder's result lines, check a one-line error."""

import json
from pathlib import Path

from typer.testing import CliRunner

from imaginenav_eval.cli.app import app

runner = CliRunner()


def run_cli(*args):
    """``imaginenav ARGS...`` in this process (paths and numbers as strings); exceptions propagate."""
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def result_lines(run) -> list[dict]:
    """The finished episodes of a run folder, in file order."""
    return [json.loads(line) for line in (Path(run) / "results.jsonl").read_text().splitlines()]


def one_line_error(res, *needles, code: int | None = 2):
    """The command failed (exit ``code``; None: any non-zero) with one line ``imaginenav: error: ...``
    that contains every needle."""
    assert res.exit_code != 0 if code is None else res.exit_code == code, res.output
    err = res.stderr if hasattr(res, "stderr") else res.output
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("imaginenav: error:")
    for n in needles:
        assert n in lines[0], lines[0]
