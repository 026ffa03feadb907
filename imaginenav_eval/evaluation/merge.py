"""``imaginenav eval merge``: join the shards of one run (``--shard i/n`` for every i) into one run folder
whose summary is the unsharded run's."""

from __future__ import annotations

import json
from pathlib import Path

from imaginenav_data.errors import UserError


def merge_runs(shard_dirs: list, out, overwrite: bool = False, maps: int = 6) -> dict:
    """Join the shards of one run (``--shard i/n`` for every i) into ``out``; returns its summary."""
    from imaginenav_data.cards import atomic_output_dir, write_json
    from imaginenav_eval.evaluation.run_config import RunOptions
    from imaginenav_eval.evaluation.run_folder import CONFIG, EPISODES, RESULTS, read_results
    from imaginenav_eval.sim.episodes import load_episodes, save_episodes

    if not shard_dirs:
        raise UserError("eval merge: give the shard folders")
    cfgs = []
    for d in shard_dirs:
        p = Path(d) / CONFIG
        if not p.exists():
            raise UserError(f"{d}: not an eval run folder (no {CONFIG})")
        try:
            cfgs.append(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError):
            raise UserError(f"{p}: unreadable run config") from None
    base = {c.get("base_digest") for c in cfgs}
    if len(base) != 1:
        raise UserError(f"{shard_dirs[1]}: is a shard of another run than {shard_dirs[0]} (other options or episodes)")
    shards = [tuple(c["config"]["shard"]) if c["config"].get("shard") else None for c in cfgs]
    if None in shards:
        d = shard_dirs[shards.index(None)]
        raise UserError(f"{d}: is not a shard (it ran without --shard)")
    n = shards[0][1]
    if any(s[1] != n for s in shards):
        raise UserError(f"shards of different counts: {', '.join(f'{i}/{m}' for i, m in shards)}")
    have = sorted(s[0] for s in shards)
    if len(set(have)) != len(have):
        dup = next(i for i in have if have.count(i) > 1)
        raise UserError(f"shard {dup}/{n} is given twice")
    missing = sorted(set(range(n)) - set(have))
    if missing:
        raise UserError(f"shards {', '.join(f'{i}/{n}' for i in missing)} are missing (need all {n})")
    from imaginenav_eval.evaluation.provenance import provenance_changes

    for d, c in zip(shard_dirs[1:], cfgs[1:]):  # one run: every shard made by the same code and checkpoints
        a, b = cfgs[0].get("provenance"), c.get("provenance")
        what = "; ".join(provenance_changes(a, b)) if a and b else "" if a == b else \
            f"no code or checkpoint digests recorded in {d if a else shard_dirs[0]}"
        if what:
            raise UserError(f"{d}: was made by other code/checkpoints than {shard_dirs[0]} ({what}); rerun the "
                            "stale shards with the current code (--overwrite), then merge")
    stale = [{**r, "shard": str(d)} for d, c in zip(shard_dirs, cfgs) for r in c.get("stale_accepted") or []]
    c0 = cfgs[0]["config"]
    cfg = RunOptions(spec=c0["spec"], source=c0["source"], size=c0["size"], max_steps=c0["max_steps"], shard=None,
                     noise=c0.get("noise"))
    records, episodes, index = [], [], {}
    errors = 0
    for d in shard_dirs:
        eps = load_episodes(Path(d) / EPISODES)
        idx = json.loads((Path(d) / ".index.json").read_text())
        for e in eps:
            k = f"{e.scene_id}::{e.episode_id}"
            if k in index:
                raise UserError(f"{d}: episode {e.episode_id} of {e.scene_id} is in two shards")
            index[k] = idx[k]
            episodes.append(e)
        res = read_results(d)
        records += [r for k, r in res.items() if k in idx]
        errp = Path(d) / "errors.jsonl"
        if errp.exists():
            failed = {json.loads(line).get("episode_id") for line in errp.read_text().splitlines() if line.strip()}
            errors += len([k for k in idx if k not in res and k.split("::", 1)[1] in failed])
    episodes.sort(key=lambda e: index[f"{e.scene_id}::{e.episode_id}"])
    records.sort(key=lambda r: r["index"])
    from imaginenav_eval.evaluation.report import write_run_report

    with atomic_output_dir(out, overwrite=overwrite, inputs=shard_dirs) as tmp:
        write_json(tmp / CONFIG, {"digest": cfg.digest(), "base_digest": cfg.digest(with_shard=False),
                                  "config": cfg.to_json(), "merged_from": [str(d) for d in shard_dirs],
                                  **({"provenance": cfgs[0]["provenance"]} if cfgs[0].get("provenance") else {}),
                                  **({"stale_accepted": stale} if stale else {})})
        save_episodes(tmp / EPISODES, episodes, split=cfg.source.get("split"))
        write_json(tmp / ".index.json", {f"{e.scene_id}::{e.episode_id}": index[f"{e.scene_id}::{e.episode_id}"]
                                         for e in episodes})
        with open(tmp / RESULTS, "w", encoding="utf-8") as fh:
            for r in records:
                fh.write(json.dumps(r, separators=(",", ":")) + "\n")
        summary = write_run_report(tmp, cfg, records, total=len(episodes), errors=errors, interrupted=False,
                                   maps=maps, timing={"merged_from": [str(d) for d in shard_dirs]})
    return summary
