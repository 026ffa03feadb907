"""The studies' stages (quickstart, horizon study): each stage is an ordinary ``imaginenav`` command
line, run in-process; a finished stage is reused when its command, less what does not change its
output, is the same."""

from __future__ import annotations

from imaginenav_data.errors import UserError


def stage_key(argv) -> list | None:
    """A stage's command without what does not change its output (``-j N``): what stage reuse compares
    (the quickstart's and the horizon study's)."""
    if not argv:
        return None
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "-j":
            skip = True
        else:
            out.append(a)
    return out


def run_stage(run_command, argv: list[str], name: str, who: str = "quickstart") -> None:
    """Run one stage as the ordinary ``imaginenav`` command line ``argv``, through ``run_command(argv)``
    (the CLI passes its own app: the studies do not import the CLI)."""
    print(f"{who}: {name}: imaginenav {' '.join(argv)}", flush=True)
    try:
        rv = run_command(argv)
    except SystemExit as exc:
        rv = exc.code
    if isinstance(rv, int) and rv:
        raise UserError(f"{who}: stage {name} failed (exit {rv}; its error is above); fix it and rerun — finished "
                        "stages are reused")
