"""The studies' stages (quickstart, horizon study): each stage is an ordinary ``imaginenav`` command
line, run in-process; a finished stage is reused when its command, less what does not change its
output, is the same."""

from __future__ import annotations

from pathlib import Path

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


def reusable(name: str, folder: Path, argv, finished: dict, made_by: dict, current: dict,
             marker: str = "card.json") -> tuple[bool, str | None]:
    """Whether a stage's folder can be reused (the quickstart's and the horizon study's stages): it holds
    its card, was made by this command (:func:`stage_key`) and by the current code and inputs
    (``current``: :mod:`provenance`, recorded per stage in ``made_by``); ``marker``: the file in the
    folder that only a finished stage writes (its card). Returns (reuse it?, what
    changed in the code/inputs when only that stops the reuse; a record from before these records
    counts as a change)."""
    from imaginenav_eval.evaluation.provenance import provenance_changes

    if not (folder / marker).exists() or stage_key(finished.get(name)) != stage_key(argv):
        return False, None
    changes = provenance_changes(made_by.get(name), current)
    return (False, "; ".join(changes)) if changes else (True, None)


def stale_eval(folder: Path) -> str | None:
    """What changed in the code/checkpoints since the eval run folder's finished episodes were made
    (None: nothing, or nothing finished), for a stage that must be redone rather than reused."""
    import json

    from imaginenav_eval.evaluation.run_config import RunOptions
    from imaginenav_eval.evaluation.run_folder import CONFIG, stale_results

    try:
        c = json.loads((folder / CONFIG).read_text())["config"]
        cfg = RunOptions(spec=c["spec"], source=c["source"], size=c["size"], max_steps=c["max_steps"],
                         noise=c.get("noise"))
    except (OSError, ValueError, KeyError, TypeError):
        return None  # not a run folder (yet): the eval command decides
    stale = stale_results(folder, cfg)
    return "; ".join(stale[2]) if stale and stale[1] else None


def redone(stale: str | None) -> str:
    """A stage's status in the reports: ran, or redone because other code/checkpoints made it."""
    return f"redone (other code/checkpoints made it: {stale})" if stale else "ran"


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
