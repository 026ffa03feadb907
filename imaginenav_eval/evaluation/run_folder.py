"""A run folder: its files, its config and digest, resume and stale checks, the results files.

A run folder ``RUN/`` holds

* ``config.json``   — the run's configuration (agent spec, episode source, simulator settings, shard)
  and its digest; a rerun with other options into the same folder is refused; and its provenance
  (toolkit version, code digest, SHA-256 of the checkpoints it reads: :mod:`provenance`): finished
  episodes that other code or checkpoints made are refused too, or kept with ``--accept-stale``,
  which config.json records (``stale_accepted``) and every summary then shows;
* ``episodes.json.gz`` — the episodes this run evaluates (the selection, after ``--limit`` and
  ``--shard``); workers read it once and then get episode *ids* only;
* ``results.jsonl`` — one JSON line per finished episode, appended (flush + fsync) as episodes finish,
  so a killed run loses at most the episodes in flight; a rerun skips the finished
  (scene, episode) pairs; ``errors.jsonl`` — episodes whose agent raised (retried by a rerun);
* ``summary.json`` / ``summary.md`` / ``summary.png`` / ``card.json`` and ``maps/`` (:mod:`report`).

Parallelism. ``-j N`` starts N worker processes with the **spawn** start method: the parent may hold
torch (the checkpoint checks load it), OpenCV and tqdm threads, and forking a multi-threaded process
can deadlock the child (Python 3.12 warns about it); every worker builds its own :class:`NavEnv` and
agent once, so the price of spawn is one import per worker, paid once per run. ``--concurrency K``
(for the ``vlm`` planner, whose episodes wait on a server) runs K episodes in threads of one process,
each thread with its own env and agent (the renderer keeps one GL context per thread).

Determinism. Every episode is seeded on its own (from the spec's seed and the episode's ids), so the
results do not depend on ``-j``, on the order episodes finish in, or on resuming. Summaries order
episodes by their index in the full episode list, so a resumed, a sharded-and-merged and an
uninterrupted run give byte-identical summaries.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from imaginenav_data.errors import UserError
from imaginenav_eval.evaluation.run_config import RunOptions
from imaginenav_eval.evaluation.selection import episode_key

RESULTS = "results.jsonl"
ERRORS = "errors.jsonl"
CONFIG = "config.json"
EPISODES = "episodes.json.gz"


def read_results(run_dir) -> dict[str, dict]:
    """Finished episodes of a run folder by key; a torn last line (killed mid-write) is ignored."""
    path = Path(run_dir) / RESULTS
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    with open(path, "rb") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if isinstance(rec, dict) and "scene_id" in rec and "episode_id" in rec:
                out[episode_key(rec["scene_id"], rec["episode_id"])] = rec
    return out


def _repair_tail(path: Path) -> None:
    """Cut a torn last line (no newline at the end) so that appends start on a fresh line."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as fh:
        data = fh.read()
        if data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        fh.truncate(cut)


class _Appender:
    def __init__(self, path: Path):
        _repair_tail(path)
        self.fh = open(path, "a", encoding="utf-8")

    def write(self, rec: dict) -> None:
        self.fh.write(json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()


def prepare_run_dir(out, cfg: RunOptions, overwrite: bool, accept_stale: bool = False) -> bool:
    """Create or reopen ``out``; returns True when resuming. Other options in ``out`` are refused, and
    so are finished episodes that other code or checkpoints made (:mod:`provenance`), unless
    ``accept_stale``: then they are kept, and config.json records that (the summaries show it)."""
    import shutil

    from imaginenav_data.cards import write_json
    from imaginenav_eval.evaluation.provenance import run_provenance

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder (the run output is a folder)")
    cfg_path = out / CONFIG
    if out.exists() and overwrite:
        shutil.rmtree(out)
    elif out.exists() and cfg_path.exists():
        try:
            old = json.loads(cfg_path.read_text())
        except (OSError, json.JSONDecodeError):
            raise UserError(f"{cfg_path}: unreadable run config (pass --overwrite to start the run afresh)") from None
        if old.get("digest") != cfg.digest():
            diff = _config_diff(old.get("config", {}), cfg.to_json())
            raise UserError(f"{out}: holds a run with other options (differs in {diff}); choose another --out, "
                            "or pass --overwrite to replace it")
        stale = stale_results(out, cfg, old)
        if stale is not None:
            prov, n, changes = stale
            from imaginenav_eval.evaluation.provenance import stale_line, stale_record

            if n and not accept_stale:
                raise UserError(stale_line(out, n, changes, "pass --overwrite to start afresh or --accept-stale "
                                                            "to keep them"))
            if n:
                old.setdefault("stale_accepted", []).append(stale_record(changes, n))
            write_json(cfg_path, {**old, "provenance": prov})  # what makes the episodes from now on
        return True
    elif out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not an eval run folder (pass --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    write_json(cfg_path, {"digest": cfg.digest(), "base_digest": cfg.digest(with_shard=False),
                          "config": cfg.to_json(), "provenance": run_provenance(cfg.spec)})
    return False


def stale_results(out, cfg: RunOptions, recorded: dict | None = None):
    """None when the run folder ``out``'s recorded provenance is the current one for ``cfg``; else
    (current provenance, finished episodes in the folder, what changed)."""
    from imaginenav_eval.evaluation.provenance import provenance_changes, run_provenance

    if recorded is None:
        try:
            recorded = json.loads((Path(out) / CONFIG).read_text())
        except (OSError, json.JSONDecodeError):
            recorded = {}
    prov = run_provenance(cfg.spec)
    changes = provenance_changes(recorded.get("provenance"), prov)
    if not changes:
        return None
    return prov, len(read_results(out)), changes


def _config_diff(a: dict, b: dict, prefix: str = "") -> str:
    keys = sorted(set(a) | set(b))
    diffs = []
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            sub = _config_diff(va, vb, f"{prefix}{k}.")
            if sub:
                diffs.append(sub)
        elif va != vb:
            diffs.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return "; ".join(diffs)[:400]


