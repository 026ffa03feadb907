"""Run summaries with bootstrap CIs, side-by-side comparison of runs, and merging shards.

Summaries are computed from the finished episodes ordered by their index in the full episode list,
with a fixed bootstrap seed, so they do not depend on ``-j``, resuming or sharding: a merged set of
shards gives exactly the summary of the unsharded run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from imaginenav_data.errors import UserError

METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "steps", "collisions")
HEADLINE = (("SR", "success"), ("SPL", "spl"), ("SoftSPL", "soft_spl"), ("DTG", "distance_to_goal"))
N_BOOT = 2000
BOOT_SEED = 0


def _agg(records: list[dict]) -> dict:
    from imaginenav_eval.sim.metrics import aggregate

    rows = [{k: (math.inf if r.get(k) is None else r[k]) for k in METRICS} for r in records]
    return aggregate(rows, keys=METRICS, n_boot=N_BOOT, seed=BOOT_SEED)


def _mean(records, key) -> float | None:
    vals = [float(r.get(key) or 0) for r in records]
    return round(sum(vals) / len(vals), 4) if vals else None


def _planner_facts(records: list[dict]) -> tuple[list[str], dict | None]:
    """(the planner's inputs over the episodes, in first-seen order; the VLM planner's key and image facts)."""
    inputs: list[str] = []
    vlm = []
    for r in records:
        ps = (r.get("info") or {}).get("planner") or {}
        for x in ps.get("inputs") or []:
            if x not in inputs:
                inputs.append(x)
        if ps.get("planner") == "vlm":
            vlm.append(ps)
    if not vlm:
        return inputs, None
    keys = sorted({p.get("api_key_env") for p in vlm} - {None})
    adapted = next((p["single_image_adapted"] for p in vlm if p.get("single_image_adapted")), None)
    return inputs, {"api_key_env": ", ".join(keys) or None,  # the variable's NAME (never the key); None: no key sent
                    "single_image": any(bool(p.get("single_image")) for p in vlm),
                    "single_image_adapted": adapted}


def summarize(records: list[dict], *, spec: dict, total: int, errors: int = 0, interrupted: bool = False,
              stopped: str | None = None) -> dict:
    """The run's summary: SR/SPL/SoftSPL/DTG (+ steps, collisions) with 95 % CIs, overall, per task and
    per category, the agent's components, the privileged list and the planner's inputs. Deterministic in
    ``records``; ``stopped``: why the run stopped early (recorded only then)."""
    records = sorted(records, key=lambda r: r["index"])
    priv = sorted({p for r in records for p in (r.get("privileged") or [])})
    per_task, per_cat = {}, {}
    for t in sorted({r["task"] for r in records}):
        sub = [r for r in records if r["task"] == t]
        per_task[t] = _agg(sub)
        for c in sorted({r["category"] for r in sub}):
            per_cat[f"{t}/{c}"] = _agg([r for r in sub if r["category"] == c])
    comps = [r.get("components") for r in records if r.get("components")]
    extras = {
        "planning_cycles_mean": _mean(records, "planning_cycles"),
        "keyframes_mean": _mean(records, "keyframes"),
        "planner_calls_mean": _mean(records, "planner_calls"),
        "planner_calls_total": int(sum(float(r.get("planner_calls") or 0) for r in records)),
        "planner_latency_s_mean": _mean(records, "planner_latency_s"),
        "planner_fallbacks_total": int(sum(float(r.get("planner_fallbacks") or 0) for r in records)),
        "prompt_tokens_total": int(sum(float(r.get("prompt_tokens") or 0) for r in records)),
        "completion_tokens_total": int(sum(float(r.get("completion_tokens") or 0) for r in records)),
        "path_length_mean": _mean(records, "path_length"),
        "called_stop_rate": _mean(records, "called_stop"),
    }
    finished = len(records)
    inputs, vlm = _planner_facts(records)
    out = {
        "agent": spec.get("agent"),
        "spec": spec,
        "privileged": priv,
        "planner_inputs": inputs,
        "components": comps[0] if comps else None,
        "episodes": {"selected": total, "finished": finished, "errors": errors, "missing": total - finished},
        "complete": finished == total,
        "interrupted": bool(interrupted),
        "overall": _agg(records),
        "per_task": per_task,
        "per_category": per_cat,
        "extras": extras,
        "episode_keys_sha256": _keys_digest(records),
    }
    if vlm is not None:
        out["vlm"] = vlm
    if stopped:
        out["stopped"] = stopped
    return out


def _keys_digest(records) -> str:
    import hashlib

    keys = "\n".join(f"{r['scene_id']}::{r['episode_id']}" for r in records)
    return hashlib.sha256(keys.encode()).hexdigest()


def fmt_ci(m: dict | None, key: str, digits: int = 3) -> str:
    if not m or key not in m:
        return "–"
    v = m[key]
    if v["mean"] is None or not math.isfinite(v["mean"]):
        return "–"
    return f"{v['mean']:.{digits}f} [{v['ci_low']:.{digits}f}, {v['ci_high']:.{digits}f}]"


def privileged_line(priv: list[str]) -> str:
    return "privileged: " + ("; ".join(priv) if priv else "none")


def summary_markdown(summary: dict, title: str = "") -> str:
    """summary.md: the headline table (overall, per task, per category) with 95 % CIs."""
    ep = summary["episodes"]
    lines = []
    if title:
        lines += [f"# {title}", ""]
    spec = summary["spec"]
    lines.append(f"agent `{spec.get('agent')}`" + (_components_text(spec) if spec.get("agent") == "imaginenav" else ""))
    if summary.get("w2i_precision") == "int8":
        lines += ["", f"Where2Imagine: int8 (`imaginenav train quantize`), `{spec.get('w2i')}`"]
    if summary.get("perception_precision") == "int8":
        lines += ["", f"perception segmenter: int8 (`imaginenav train quantize`), `{spec.get('perception')}`"]
    lines.append("")
    lines.append(privileged_line(summary["privileged"]))
    if summary.get("noise"):
        lines += ["", f"noise: {summary['noise']}"]
    lines.append("")
    inputs = summary.get("planner_inputs")
    if inputs or (inputs is not None and spec.get("agent") == "imaginenav"):
        lines.append("planner inputs: " + (", ".join(inputs) or "none"))
        lines.append("")
    vlm = summary.get("vlm")
    if vlm:
        lines.append("VLM: " + (f"API key from ${vlm['api_key_env']}" if vlm["api_key_env"] else "no API key sent")
                     + ("; one stitched image per request" if vlm["single_image"] else "")
                     + (f" (adapted after the server refused several: {vlm['single_image_adapted'][:160]})"
                        if vlm["single_image_adapted"] else ""))
        lines.append("")
    state = "complete" if summary["complete"] else (
        f"INCOMPLETE: {ep['missing']} of {ep['selected']} episodes not finished"
        + (f" ({ep['errors']} raised errors, see errors.jsonl)" if ep["errors"] else "")
        + (" — interrupted" if summary.get("interrupted") else "")
        + (f" — stopped: {summary['stopped']}" if summary.get("stopped") else "")
        + "; rerun the same command to continue")
    lines.append(f"{ep['finished']} of {ep['selected']} episodes — {state}")
    lines.append("")
    if summary.get("stale_accepted"):
        from imaginenav_eval.evaluation.provenance import stale_text

        lines += [f"STALE: {stale_text(summary['stale_accepted'])}.", ""]
    lines.append(f"| set ({privileged_line(summary['privileged'])}) | episodes | SR | SPL | SoftSPL | DTG (m) |")
    lines.append("| --- | ---: | --- | --- | --- | --- |")

    def row(name, m):
        cells = [fmt_ci(m, k, 2 if k == "distance_to_goal" else 3) for _, k in HEADLINE]
        lines.append(f"| {name} | {m.get('episodes', 0)} | " + " | ".join(cells) + " |")

    row("all", summary["overall"])
    for t, m in summary["per_task"].items():
        row(t, m)
    for c, m in summary["per_category"].items():
        row(c, m)
    lines.append("")
    lines.append("95 % percentile-bootstrap confidence intervals (2,000 resamples, seed 0). "
                 "DTG: geodesic distance to the goal at the end (m).")
    ex = summary["extras"]
    lines.append("")
    lines.append(f"planning cycles/episode {ex['planning_cycles_mean']}, keyframes/episode {ex['keyframes_mean']}, "
                 f"planner calls/episode {ex['planner_calls_mean']} (total {ex['planner_calls_total']}, "
                 f"fallbacks {ex['planner_fallbacks_total']}), tokens {ex['prompt_tokens_total']} prompt + "
                 f"{ex['completion_tokens_total']} completion")
    return "\n".join(lines) + "\n"


def _components_text(spec: dict) -> str:
    keys = ("imagination", "nvs", "memory", "planner", "controller", "detector")
    text = ", ".join(f"{k} {spec.get(k)}" + (" with the VLM's inputs" if k == "planner" and
                                              spec.get("planner_inputs") == "vlm" else "") for k in keys)
    return f" ({text}, T={spec.get('cycle_steps')})"


# ====================================================================== compare


def load_summary(run) -> dict:
    p = Path(run)
    f = p / "summary.json" if p.is_dir() else p
    if not f.exists():
        raise UserError(f"{run}: no summary.json (not an eval run folder, or the run never started)")
    try:
        return json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{f}: unreadable summary ({exc})") from None


def paired_delta(a: list[dict], b: list[dict], key: str, task: str | None = None, n_boot: int = 2000,
                 seed: int = 0) -> dict | None:
    """Mean of ``a[key] - b[key]`` over the episodes both finished (optionally one task), with a 95 %
    paired percentile-bootstrap CI: rows run on the same episodes, so pairing removes the episodes'
    own difficulty from the comparison (far tighter than comparing two CIs)."""
    return _paired(((1.0, a), (-1.0, b)), key, task, n_boot, seed)


def did_delta(a0: list[dict], a1: list[dict], b0: list[dict], b1: list[dict], key: str, task: str | None = None,
              n_boot: int = 2000, seed: int = 0) -> dict | None:
    """Difference in differences: the mean over the episodes all four runs finished of ``(a1 - a0) - (b1 - b0)``
    in ``key`` (how much more ``a`` changes than ``b`` between two conditions, say noise-free and noisy), with
    the same paired bootstrap CI as :func:`paired_delta`."""
    return _paired(((-1.0, a0), (1.0, a1), (1.0, b0), (-1.0, b1)), key, task, n_boot, seed)


def _paired(terms, key: str, task: str | None, n_boot: int, seed: int) -> dict | None:
    """Mean and 95 % percentile-bootstrap CI (resampling episodes) of sum(w * run[key]) over ``terms`` of
    (weight w, records), on the episodes every run finished; None when there is none."""
    import numpy as np

    from imaginenav_eval.evaluation.selection import episode_key

    def table(recs):
        return {episode_key(r["scene_id"], r["episode_id"]): r for r in recs if task is None or r["task"] == task}

    tables = [(w, table(recs)) for w, recs in terms]
    first = tables[0][1]
    common = sorted(set.intersection(*(set(t) for _, t in tables)), key=lambda k: first[k]["index"])
    if not common:
        return None
    d = np.array([sum(w * float(t[k][key] or 0.0) for w, t in tables) for k in common])
    rng = np.random.default_rng(seed)
    boots = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return {"mean": float(d.mean()), "ci_low": float(lo), "ci_high": float(hi), "episodes": len(common)}


def delta_cell(m: dict | None) -> str:
    if m is None:
        return "–"
    mark = " ▲" if m["ci_low"] > 0 else " ▼" if m["ci_high"] < 0 else ""
    return f"{100 * m['mean']:+.1f} [{100 * m['ci_low']:+.1f}, {100 * m['ci_high']:+.1f}]{mark}"


def overlaps(a: dict, b: dict) -> bool:
    return not (a["ci_high"] < b["ci_low"] or b["ci_high"] < a["ci_low"])


def task_sets(sums: list[dict]) -> list[tuple[str | None, str]]:
    """The sets a comparison reports, as (task or None for every episode, its label): every episode, then each
    task, when the runs hold more than one; runs of a single task get one set under that task's name (its
    per-task figures would repeat the overall ones)."""
    tasks = sorted({t for s in sums for t in s["per_task"]})
    if len(tasks) == 1:
        return [(None, tasks[0])]
    return [(None, "all")] + [(t, t) for t in tasks]


def set_metrics(summary: dict, task: str | None) -> dict | None:
    """A summary's metrics for one set of :func:`task_sets` (None: every episode; else that task's, if any)."""
    return summary["overall"] if task is None else summary["per_task"].get(task)


def compare_markdown(runs: list, names: list[str] | None = None, did: bool = False,
                     sums: list[dict] | None = None) -> str:
    """Runs side by side: each cell ``mean [lo, hi]``; a ``≈`` marks a value whose CI overlaps the
    first run's (the difference is not significant at 95 %); ``▲``/``▼`` marks one that does not.
    ``did`` (exactly four runs A0 A1 B0 B1): also the difference in differences (A1 - A0) - (B1 - B0)."""
    if did and len(runs) != 4:
        raise UserError(f"--did: give exactly four runs, A0 A1 B0 B1 (the difference in differences is "
                        f"(A1 - A0) - (B1 - B0)); got {len(runs)}")
    sums = sums if sums is not None else [load_summary(r) for r in runs]
    names = names or [Path(r).name or str(r) for r in runs]
    lines = ["| metric | set | " + " | ".join(names) + " |", "| --- | --- |" + " --- |" * len(names)]
    for label, key in HEADLINE:
        for st, st_label in task_sets(sums):
            ms = [set_metrics(s, st) for s in sums]
            if all(m is None or key not in m for m in ms):
                continue
            cells = []
            base = ms[0][key] if ms[0] and key in ms[0] else None
            for j, m in enumerate(ms):
                txt = fmt_ci(m, key, 2 if key == "distance_to_goal" else 3)
                if j > 0 and base is not None and m and key in m:
                    if overlaps(base, m[key]):
                        txt += " ≈"
                    else:
                        txt += " ▲" if m[key]["mean"] > base["mean"] else " ▼"
                cells.append(txt)
            lines.append(f"| {label} | {st_label} | " + " | ".join(cells) + " |")
    ep_row = " | ".join(f"{s['episodes']['finished']}/{s['episodes']['selected']}" for s in sums)
    lines.append(f"| episodes | finished | {ep_row} |")
    out = ["Runs side by side, 95 % bootstrap CIs. ≈: the CI overlaps the first run's (no significant "
           "difference); ▲/▼: higher/lower with non-overlapping CIs.", ""]
    for n, s in zip(names, sums):
        out.append(f"- **{n}**: agent `{s['spec'].get('agent')}`"
                   + (_components_text(s["spec"]) if s["spec"].get("agent") == "imaginenav" else "")
                   + f"; {privileged_line(s['privileged'])}"
                   + (f"; planner inputs: {', '.join(s['planner_inputs'])}" if s.get("planner_inputs") else "")
                   + ("" if s["complete"] else " (INCOMPLETE)")
                   + (" (STALE: results of other code/checkpoints kept with --accept-stale)"
                      if s.get("stale_accepted") else ""))
    digests = {s.get("episode_keys_sha256") for s in sums}
    if len(digests) > 1:
        out.append("")
        out.append("warning: the runs did not finish the same episodes; their numbers are not paired.")
    records: dict = {}  # each run's results read once for both tables
    extra = paired_vs_first(runs, names, sums, records) + (did_lines(runs, names, sums, records) if did else [])
    return "\n".join(out + [""] + lines + extra) + "\n"


def compare_plot(runs: list, path, names: list[str] | None = None, title: str = "",
                 sums: list[dict] | None = None) -> Path:
    """A picture of :func:`compare_markdown`'s headline: SR and SPL of each run (bars, 95 % bootstrap CIs as
    error bars), grouped by task set (every episode, then each task, when the runs hold more than one).
    Each run's privileged list decides its hatch: hatched bars used privileged information. ``sums``: the
    runs' summaries when the caller has loaded them already."""
    from imaginenav_data.plots import _plt

    sums = sums if sums is not None else [load_summary(r) for r in runs]
    names = names or [Path(r).name or str(r) for r in runs]
    sets = task_sets(sums)
    plt = _plt()
    width = 0.8 / len(runs)
    fig, axes = plt.subplots(1, 2, figsize=(max(6.0, 1.2 + 0.55 * len(runs) * len(sets)) * 2, 4.2), dpi=110)
    colours = plt.get_cmap("tab10")
    for ax, (label, key) in zip(axes, (("SR", "success"), ("SPL", "spl"))):
        for j, (s, name) in enumerate(zip(sums, names)):
            xs, ys, lo, hi = [], [], [], []
            for k, (st, _) in enumerate(sets):
                m = set_metrics(s, st)
                v = m.get(key) if m else None
                if not v or v.get("mean") is None or not math.isfinite(v["mean"]):
                    continue
                xs.append(k - 0.4 + width * (j + 0.5))
                ys.append(v["mean"])
                lo.append(v["mean"] - v["ci_low"])
                hi.append(v["ci_high"] - v["mean"])
            ax.bar(xs, ys, width * 0.92, yerr=[lo, hi], capsize=2, color=colours(j % 10),
                   hatch="//" if s.get("privileged") else None, edgecolor="white", linewidth=0,
                   label=name if key == "success" else None)
        ax.set_xticks(range(len(sets)), [st_label for _, st_label in sets])
        ax.set_ylim(0, 1)
        ax.set_ylabel(f"{label} (95 % CI)")
        ax.grid(axis="y", alpha=0.3)
    ncol = min(len(runs), 4)
    rows = -(-len(runs) // ncol)
    fig.legend(fontsize=8, loc="lower center", ncol=ncol, frameon=False)
    n = {s["episodes"]["finished"] for s in sums}
    fig.suptitle(title or f"eval compare: {len(runs)} runs, {'/'.join(str(k) for k in sorted(n))} episodes "
                 "(hatched: privileged information)", fontsize=10)
    fig.tight_layout(rect=(0, 0.04 + 0.05 * rows, 1, 1))
    path = Path(path)
    fig.savefig(path, format="png", metadata={"Software": None})
    plt.close(fig)
    return path


def did_lines(runs: list, names: list[str], sums: list[dict], records: dict | None = None) -> list[str]:
    """Markdown lines: the difference in differences (run 2 - run 1) - (run 4 - run 3) in SR and SPL, overall
    and per task, on the episodes all four finished (percentage points, 95 % paired bootstrap CI)."""
    for r in runs:
        if not Path(r).is_dir():
            raise UserError(f"--did: {r} is not a run folder with per-episode results")
    recs = [_run_records(r, records) for r in runs]
    a, b = f"({names[1]} − {names[0]})", f"({names[3]} − {names[2]})"
    return _delta_table(
        [(f"{a} − {b}", lambda key, st: did_delta(*recs, key, task=st))], sums, "difference in differences",
        f"Difference in differences: {a} − {b}, per episode, on the episodes all four finished "
        "(percentage points, 95 % paired bootstrap CI; ▲/▼ where the CI excludes 0).")


def paired_vs_first(runs: list, names: list[str], sums: list[dict], records: dict | None = None) -> list[str]:
    """Markdown lines: every run minus the first on the episodes both finished (ΔSR, ΔSPL overall and
    per task, percentage points, 95 % paired bootstrap CI) — what separates rows whose CIs overlap.
    Empty when fewer than two runs have per-episode records."""
    if len(runs) < 2 or not Path(runs[0]).is_dir():
        return []
    return paired_pairs(
        [(name, r, runs[0]) for name, r in zip(names[1:], runs[1:])], sums,
        f"Paired differences: each run minus **{names[0]}** on the episodes both finished (percentage "
        "points, 95 % paired bootstrap CI; ▲/▼ where the CI excludes 0; n: the episodes paired).", records)


def paired_pairs(pairs: list[tuple[str, str, str]], sums: list[dict], caption: str,
                 records: dict | None = None) -> list[str]:
    """Markdown lines: for each ``(label, run_a, run_b)``, run_a minus run_b on the episodes both finished
    (ΔSR, ΔSPL overall and per task over the tasks in ``sums``, percentage points, 95 % paired bootstrap
    CI). Pairs whose runs lack per-episode records are left out; empty when none is left. ``records``: a
    dict the caller shares between tables so each run's results are read once."""
    records = {} if records is None else records

    def recs(run):
        return _run_records(run, records)

    rows = [(label, lambda key, st, a=a, b=b: paired_delta(recs(a), recs(b), key, task=st))
            for label, a, b in pairs if recs(a) and recs(b)]
    return _delta_table(rows, sums, "run", caption) if rows else []


def _run_records(run, records: dict | None) -> list[dict]:
    """A run folder's per-episode records ([] for no folder), read once per ``records`` dict."""
    from imaginenav_eval.evaluation.run_folder import read_results

    records = {} if records is None else records
    if run not in records:
        records[run] = list(read_results(run).values()) if Path(run).is_dir() else []
    return records[run]


def _delta_table(rows, sums: list[dict], first_header: str, caption: str) -> list[str]:
    """Markdown lines: a caption and a table of paired differences, one row per ``(label, delta)`` where
    ``delta(key, task)`` is a :func:`paired_delta`-style dict or None; ΔSR and ΔSPL overall and per task.
    A set no row has a difference for (an InsINav column when a run of the pairs is ObjectNav-only) is
    left out rather than printed as a column of dashes."""
    sets = task_sets(sums)
    table = [(label, {(st, key): delta(key, st) for st, _ in sets for key in ("success", "spl")})
             for label, delta in rows]
    kept = [(st, st_label) for st, st_label in sets
            if any(d[(st, key)] for _, d in table for key in ("success", "spl"))] or sets
    head = " | ".join(f"{st_label} ΔSR | {st_label} ΔSPL" for _, st_label in kept)
    lines = ["", caption, "", f"| {first_header} | n | {head} |",
             "| --- | ---: | " + " | ".join("---" for _ in range(2 * len(kept))) + " |"]
    for label, d in table:
        cells = [delta_cell(d[(st, key)]) for st, _ in kept for key in ("success", "spl")]
        n = max((m["episodes"] for m in d.values() if m), default=0)
        lines.append(f"| {label} | {n} | " + " | ".join(cells) + " |")
    return lines


# ====================================================================== merge
