"""``imaginenav eval ablation --preset table2|memory``: the paper's ablation rows as eval runs.

Each row is one ordinary, resumable run folder ``OUT/rows/<row>/`` (same episodes for every row, so
the rows are paired); ``OUT/ablation.md`` puts our numbers (95 % CIs) beside the paper's, with the
privileged list of every row, and ``OUT/ablation.png`` charts them.

* ``table2`` — the paper's Table 2 (imagination / Where2Imagine / NVS / memory; ObjectNav and InsINav).
  The paper's NVS model is PolyOculus; ours is ``warp`` (geometric splatting of the panorama), so the
  three PolyOculus rows are run with ``--nvs warp`` — not the same model, and said so in the table.
  Two controls follow (not in the paper): ``mean-oracle`` (every view gets the Where2Imagine run's
  train-mean waypoint) and ``uniform-w2i-oracle`` (straight ahead at the model's mean predicted distance),
  each paired with row 3 (``w2i-oracle``): if Where2Imagine does not beat them, what helps is not what it
  learned from the view.
* ``memory`` — the memory table (w/o, full, uniform 0.8, selective global, selective incremental, with
  the average number of keyframes), on ObjectNav, with Where2Imagine + ``warp`` (the paper's
  PolyOculus setting: its w/o row equals Table 2's row 6).

* ``horizon`` — the horizon study (T = 8…15): for each T the pairs are rebuilt from the demonstrations
  with ``--horizon T``, Where2Imagine is retrained, and the memory-free framework is evaluated with real
  panoramic views (``--nvs oracle``) and the T-step rule at T (:mod:`imaginenav_eval.horizon`).

``--reuse DIR`` (another ablation folder, or run folders): a row whose options equal a finished run's
(the same agent spec, image size, step limit and episode source, that run's task filter covering this
one's) takes that run's episode results instead of running them again — the memory table's w/o and
Selective (Global) rows are Table 2's rows 6 and 7 on ObjectNav. The card lists what was reused.
A run whose episodes other code or checkpoints made (:mod:`imaginenav_eval.evaluation.provenance`) is refused
before any row runs, as is a row folder holding such episodes; ``--accept-stale`` uses and keeps them,
and ablation.md, the card and the row's summary say so.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from imaginenav_data.errors import UserError


@dataclasses.dataclass(frozen=True)
class Row:
    name: str
    label: str
    overrides: dict
    paper: dict  # metric -> paper value (percent)
    vs: str | None = None  # the row this one adds a component to (its paired comparison)
    control_of: str | None = None  # a control (not in the paper): the row it is compared with, that row minus this


TABLE2 = [
    Row("no-imagination", "✗ / ✗ / Oracle / ✗", {"imagination": "none", "nvs": "oracle", "memory": "none"},
        {"objectnav_sr": 43.0, "objectnav_spl": 24.7, "insinav_sr": 34.9, "insinav_spl": 24.1}),
    Row("uniform-oracle", "✓ / ✗ / Oracle / ✗", {"imagination": "uniform", "nvs": "oracle", "memory": "none"},
        {"objectnav_sr": 55.0, "objectnav_spl": 27.6, "insinav_sr": 47.2, "insinav_spl": 34.4}, vs="no-imagination"),
    Row("w2i-oracle", "✓ / ✓ / Oracle / ✗", {"imagination": "where2imagine", "nvs": "oracle", "memory": "none"},
        {"objectnav_sr": 64.0, "objectnav_spl": 28.3, "insinav_sr": 50.3, "insinav_spl": 36.7}, vs="uniform-oracle"),
    Row("w2i-oracle-memory", "✓ / ✓ / Oracle / ✓",
        {"imagination": "where2imagine", "nvs": "oracle", "memory": "global"},
        {"objectnav_sr": 70.0, "objectnav_spl": 36.9, "insinav_sr": 51.9, "insinav_spl": 38.2}, vs="w2i-oracle"),
    Row("uniform-warp", "✓ / ✗ / warp (paper: PolyOculus) / ✗",
        {"imagination": "uniform", "nvs": "warp", "memory": "none"},
        {"objectnav_sr": 49.0, "objectnav_spl": 23.3, "insinav_sr": 37.2, "insinav_spl": 23.0}, vs="uniform-oracle"),
    Row("w2i-warp", "✓ / ✓ / warp (paper: PolyOculus) / ✗",
        {"imagination": "where2imagine", "nvs": "warp", "memory": "none"},
        {"objectnav_sr": 56.0, "objectnav_spl": 24.3, "insinav_sr": 43.4, "insinav_spl": 30.3}, vs="uniform-warp"),
    Row("w2i-warp-memory", "✓ / ✓ / warp (paper: PolyOculus) / ✓",
        {"imagination": "where2imagine", "nvs": "warp", "memory": "global"},
        {"objectnav_sr": 67.0, "objectnav_spl": 30.4, "insinav_sr": 48.8, "insinav_spl": 33.1}, vs="w2i-warp"),
    # controls for what Where2Imagine learns (not in the paper): the same views and memory as row 3, with every
    # view's waypoint the run's train mean, or straight ahead at the model's mean predicted distance
    Row("mean-oracle", "control: train-mean waypoint / Oracle / ✗",
        {"imagination": "train-mean", "nvs": "oracle", "memory": "none"}, {}, control_of="w2i-oracle"),
    Row("uniform-w2i-oracle", "control: uniform at Where2Imagine's mean distance / Oracle / ✗",
        {"imagination": "uniform-w2i", "nvs": "oracle", "memory": "none"}, {}, control_of="w2i-oracle"),
]
MEMORY = [
    Row("memory-none", "w/o", {"imagination": "where2imagine", "nvs": "warp", "memory": "none"},
        {"objectnav_sr": 56.0, "objectnav_spl": 24.3, "keyframes": None}),
    Row("memory-full", "Full", {"imagination": "where2imagine", "nvs": "warp", "memory": "full"},
        {"objectnav_sr": 56.0, "objectnav_spl": 26.2, "keyframes": 122.3}, vs="memory-none"),
    Row("memory-uniform", "Uniform 0.8/0.8/0.8", {"imagination": "where2imagine", "nvs": "warp", "memory": "uniform"},
        {"objectnav_sr": 65.0, "objectnav_spl": 28.2, "keyframes": 58.3}, vs="memory-none"),
    Row("memory-global", "Selective (Global) 0.8/0.73/0.6",
        {"imagination": "where2imagine", "nvs": "warp", "memory": "global"},
        {"objectnav_sr": 67.0, "objectnav_spl": 30.4, "keyframes": 21.8}, vs="memory-none"),
    Row("memory-incremental", "Selective (Incremental) 0.8/0.73/0.6",
        {"imagination": "where2imagine", "nvs": "warp", "memory": "incremental"},
        {"objectnav_sr": 64.0, "objectnav_spl": 28.1, "keyframes": 21.8}, vs="memory-global"),
]
PRESETS = {"table2": (TABLE2, "all"), "memory": (MEMORY, "objectnav"), "horizon": (None, "objectnav")}


def _run_dirs(paths) -> list[Path]:
    """Run folders under ``paths`` (a run folder itself, or an ablation folder's ``rows/*``)."""
    from imaginenav_eval.evaluation.run_folder import CONFIG

    found = []
    for p in paths or []:
        p = Path(p)
        if not p.is_dir():
            raise UserError(f"--reuse {p}: no such folder")
        cands = [p] if (p / CONFIG).exists() else sorted(d for d in (p / "rows").glob("*") if (d / CONFIG).exists())
        if not cands:
            raise UserError(f"--reuse {p}: neither a run folder (config.json) nor an ablation folder "
                            "(rows/*/config.json)")
        found += cands
    return found


def _covers(run_source: dict, source: dict) -> bool:
    """The other run's episodes are (some of) this row's: the same episode source, and its task is
    this row's, ``all``, or one task of this row's ``all`` (that run then seeds those episodes only)."""
    a = {k: v for k, v in run_source.items() if k != "task"}
    b = {k: v for k, v in source.items() if k != "task"}
    return a == b and (run_source.get("task") in ("all", source.get("task")) or source.get("task") == "all")


def _reuse_sources(row_dir: Path, cfg, episodes, indices, reuse_dirs) -> list[tuple[Path, dict, list[str], int]]:
    """The runs among ``reuse_dirs`` with the options of ``cfg`` that have episodes for this row:
    (folder, its results, what differs in the code/checkpoints that made them — empty when nothing
    does —, how many episodes it would give)."""
    from imaginenav_eval.evaluation.provenance import provenance_changes, run_provenance
    from imaginenav_eval.evaluation.run_folder import CONFIG, read_results
    from imaginenav_eval.evaluation.selection import episode_key

    want = cfg.to_json()
    mine = set(read_results(row_dir)) if Path(row_dir).exists() else set()
    keys = [episode_key(episodes[i].scene_id, episodes[i].episode_id) for i in indices]
    found = []
    for d in reuse_dirs:
        try:
            rec = json.loads((d / CONFIG).read_text())
        except (OSError, ValueError):
            continue
        other = rec.get("config", {})
        if other.get("spec") != want["spec"] or other.get("size") != want["size"] or \
                other.get("max_steps") != want["max_steps"] or other.get("shard") or \
                not _covers(other.get("source", {}), want["source"]):
            continue
        if d.resolve() == Path(row_dir).resolve():
            continue
        theirs = read_results(d)
        n = sum(k in theirs and k not in mine for k in keys)
        if not n:
            continue
        changes = provenance_changes(rec.get("provenance"), run_provenance(cfg.spec))
        if not changes and rec.get("stale_accepted"):  # it kept older results itself
            from imaginenav_eval.evaluation.provenance import stale_text

            changes = [f"it holds {stale_text(rec['stale_accepted'])}"]
        found.append((d, theirs, changes, n))
    return found


def check_reuse(row_dir: Path, cfg, episodes, indices, reuse_dirs) -> None:
    """A one-line error for the first ``--reuse`` run whose episodes for this row other code or
    checkpoints made (checked for every row before any row runs)."""
    for d, _theirs, changes, n in _reuse_sources(row_dir, cfg, episodes, indices, reuse_dirs):
        if changes:
            from imaginenav_eval.evaluation.provenance import stale_line

            raise UserError(stale_line(f"--reuse {d}", n, changes, "leave it out to run the row afresh, or pass "
                                                                  "--accept-stale to use them"))


def seed_from_reuse(row_dir: Path, cfg, episodes, indices, reuse_dirs, accept_stale: bool = False) -> dict | None:
    """Copy the finished episodes of runs with the same options as ``cfg`` into ``row_dir`` (its
    results then count as this row's; the runner resumes from them). Several runs may each cover a
    part (e.g. an ObjectNav-only run and an all-task run for an all-task row). A run made by other
    code or checkpoints is refused, or with ``accept_stale`` used and recorded in the row's
    config.json (its summary shows it). Returns what was reused (``from``: the runs that gave
    episodes, ``episodes``: how many, ``stale``: the runs other code made and what changed)."""
    from imaginenav_data.cards import write_json
    from imaginenav_eval.evaluation.provenance import stale_record
    from imaginenav_eval.evaluation.run_folder import CONFIG, RESULTS, _Appender, prepare_run_dir, read_results
    from imaginenav_eval.evaluation.selection import episode_key

    given: dict[str, int] = {}
    stale: dict[str, str] = {}
    mine = None
    for d, theirs, changes, _n in _reuse_sources(row_dir, cfg, episodes, indices, reuse_dirs):
        if changes and not accept_stale:
            check_reuse(row_dir, cfg, episodes, indices, [d])
        if mine is None:
            prepare_run_dir(row_dir, cfg, overwrite=False, accept_stale=accept_stale)
            mine = read_results(row_dir)
        app = _Appender(Path(row_dir) / RESULTS)
        n = 0
        try:
            for i in indices:
                e = episodes[i]
                k = episode_key(e.scene_id, e.episode_id)
                if k in theirs and k not in mine:
                    rec = {**theirs[k], "index": int(i), "reused_from": str(d)}
                    app.write(rec)
                    mine[k] = rec
                    n += 1
        finally:
            app.close()
        if n:
            given[str(d)] = n
        if n and changes:
            stale[str(d)] = "; ".join(changes)
            path = Path(row_dir) / CONFIG
            rec = json.loads(path.read_text())
            rec.setdefault("stale_accepted", []).append(stale_record(changes, n, **{"from": str(d)}))
            write_json(path, rec)
    if not given:
        return None
    return {"from": ", ".join(given), "episodes": sum(given.values()), "per_run": given,
            **({"stale": stale} if stale else {})}


def run_ablation(preset: str, out, base_spec, episodes, source, indices, *, size: int, max_steps: int,
                 workers: int, overwrite: bool, progress: bool, rows: list[str] | None = None,
                 reuse=None, report_only: bool = False, accept_stale: bool = False, noise: dict | None = None) -> dict:
    """Run every row of ``preset`` into ``out/rows/<row>`` (resuming), then write the table and chart.
    Finished episodes (a row's own, or a ``--reuse`` run's) that other code or checkpoints made are
    refused before any row runs, unless ``accept_stale`` (then kept, and said so in ablation.md)."""
    import shutil

    from imaginenav_data.cards import make_card, write_json
    from imaginenav_eval.agents import make_agent as build_agent
    from imaginenav_eval.evaluation.run_config import RunOptions, validate_spec
    from imaginenav_eval.evaluation.runner import run_eval

    table, _ = PRESETS[preset]
    reuse_dirs = _run_dirs(reuse)
    chosen = [r for r in table if rows is None or r.name in rows]
    if rows:
        unknown = sorted(set(rows) - {r.name for r in table})
        if unknown:
            raise UserError(f"--row {unknown[0]!r}: not a row of {preset} ({', '.join(r.name for r in table)})")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder")
    marker = out / "ablation.json"
    if report_only and not marker.exists():
        raise UserError(f"{out}: no ablation here to report on (run it first, without --report-only)")
    if out.exists() and overwrite and not report_only:
        shutil.rmtree(out)
    elif out.exists() and any(out.iterdir()) and not marker.exists():
        raise UserError(f"{out}: exists and is not an ablation folder (pass --overwrite to replace it)")
    specs = []
    for r in chosen:  # every row's options are checked before any row runs
        spec = dataclasses.replace(base_spec, **r.overrides)
        if spec.memory in ("none", "full"):  # no thresholds there: the row equals (and reuses) other runs'
            spec = dataclasses.replace(spec, memory_thresholds=None)
        validate_spec(spec)
        if noise:
            from imaginenav_eval.evaluation.run_config import check_noise_for_spec
            from imaginenav_eval.sim.noise import NoiseOptions

            check_noise_for_spec(NoiseOptions.from_json(noise), spec)
        if not report_only:
            build_agent(spec)
        specs.append(spec)
    if not report_only and not accept_stale:  # stale results stop the ablation before any row runs
        from imaginenav_eval.evaluation.run_folder import CONFIG, stale_results

        for r, spec in zip(chosen, specs):
            cfg = RunOptions(spec=spec.to_json(), source=source, size=size, max_steps=max_steps, noise=noise)
            row_dir = out / "rows" / r.name
            if (row_dir / CONFIG).exists():
                try:
                    same = json.loads((row_dir / CONFIG).read_text()).get("digest") == cfg.digest()
                except (OSError, ValueError):
                    same = False  # the runner names the unreadable file
                stale = stale_results(row_dir, cfg) if same else None
                if stale and stale[1]:
                    from imaginenav_eval.evaluation.provenance import stale_line

                    raise UserError(stale_line(row_dir, stale[1], stale[2], "pass --overwrite to start afresh or "
                                                                            "--accept-stale to keep them"))
            if reuse_dirs:
                check_reuse(row_dir, cfg, episodes, indices, reuse_dirs)
    out.mkdir(parents=True, exist_ok=True)
    if not report_only:
        write_json(marker, {"preset": preset, "rows": [r.name for r in chosen]})
    results, reused = [], {}
    for r, spec in zip(chosen, specs):
        cfg = RunOptions(spec=spec.to_json(), source=source, size=size, max_steps=max_steps, noise=noise)
        got = seed_from_reuse(out / "rows" / r.name, cfg, episodes, indices, reuse_dirs, accept_stale) \
            if reuse_dirs and not report_only else None
        if got:
            reused[r.name] = got
        if progress:
            extra = f"; {got['episodes']} episodes reused from {got['from']}" if got else ""
            if got and got.get("stale"):
                extra += f" (other code/checkpoints made those of {', '.join(got['stale'])}: kept, --accept-stale)"
            print(f"ablation {preset}: row {r.name} ({row_label(r, spec.to_json())}){extra}")
        if report_only:  # what has finished so far (another process may still be running the rows)
            from imaginenav_eval.evaluation.report import run_config_json
            from imaginenav_eval.evaluation.results import summarize
            from imaginenav_eval.evaluation.run_folder import read_results
            from imaginenav_eval.evaluation.selection import episode_key

            wanted = {episode_key(episodes[i].scene_id, episodes[i].episode_id) for i in indices}
            recs = [v for k, v in read_results(out / "rows" / r.name).items() if k in wanted]
            summary = summarize(recs, spec=cfg.spec, total=len(indices))
            kept = run_config_json(out / "rows" / r.name).get("stale_accepted")
            results.append((r, {**summary, "stale_accepted": kept} if kept else summary))
            continue
        res = run_eval(out / "rows" / r.name, cfg, episodes, indices, workers=workers, progress=progress, maps=3,
                       accept_stale=accept_stale)
        results.append((r, res.summary))
    from imaginenav_eval.evaluation.run_folder import read_results

    records = {r.name: list(read_results(out / "rows" / r.name).values()) for r in chosen}
    md = ablation_markdown(preset, results, records)
    if noise:  # every row ran under the same simulator noise: said once, under the title
        from imaginenav_eval.sim.noise import NoiseOptions

        head, _, rest = md.partition("\n")
        md = f"{head}\n\nnoise (every row): {NoiseOptions.from_json(noise).label()}\n{rest}"
    tmp = out / ".ablation.md.tmp"
    tmp.write_text(md)
    tmp.replace(out / "ablation.md")
    ablation_chart(preset, results, out / "ablation.png")
    if report_only:
        return {"rows": [(r.name, s) for r, s in results], "markdown": md}
    card = make_card("eval-ablation", config={"preset": preset, "base_spec": base_spec.to_json(), "source": source,
                                              "size": size, "max_steps": max_steps,
                                              **({"noise": noise} if noise else {})},
                     rows={r.name: {"overrides": r.overrides, "episodes": s["episodes"], "privileged": s["privileged"],
                                    "reused": reused.get(r.name),
                                    **({"stale_accepted": s["stale_accepted"]} if s.get("stale_accepted") else {})}
                           for r, s in results})
    write_json(out / "card.json", card)
    return {"rows": [(r.name, s) for r, s in results], "markdown": md}


def _cell(summary, task, key):
    from imaginenav_eval.evaluation.results import fmt_ci

    m = summary["per_task"].get(task)
    if not m:
        return "–"
    if key in ("success", "spl"):
        v = m[key]
        return f"{100 * v['mean']:.1f} [{100 * v['ci_low']:.1f}, {100 * v['ci_high']:.1f}]"
    return fmt_ci(m, key)


TASK_NAMES = (("objectnav", "ObjectNav"), ("insinav", "InsINav"))


def _tasks(preset: str, results) -> list[tuple[str, str]]:
    """The task columns: both for Table 2; for the memory table (ObjectNav in the paper) the tasks
    the rows ran (``--task all`` adds InsINav)."""
    if preset == "table2":
        return list(TASK_NAMES)
    ran = [(t, n) for t, n in TASK_NAMES if any(t in s["per_task"] for _, s in results)]
    return ran or [TASK_NAMES[0]]


def paired_markdown(preset: str, results, records: dict) -> list[str]:
    from imaginenav_eval.evaluation.results import delta_cell, paired_delta

    tasks = _tasks(preset, results)
    names = {r.name for r, _ in results}
    rows = [(r, r.vs) for r, _ in results if r.vs in names]
    controls = [(r.control_of, r) for r, _ in results if r.control_of in names]
    if not rows and not controls:
        return []
    by = {r.name: r for r, _ in results}
    head = " | ".join(f"{t} ΔSR | {t} ΔSPL" for _, t in tasks)

    def table(intro: str, second: str) -> list[str]:
        return ["", intro, "", f"| row | {second} | {head} |",
                "| --- | --- | " + " | ".join("---" for _ in range(2 * len(tasks))) + " |"]

    lines = []
    if rows:
        lines += table("Paired differences (the row minus the row it adds a component to, on the episodes both "
                       "finished; percentage points, 95 % paired bootstrap CI; ▲/▼ where the CI excludes 0), with the "
                       "paper's difference in parentheses:", "vs")
    for r, vs in rows:
        cells = []
        for t, _ in tasks:
            for key, pk in (("success", "sr"), ("spl", "spl")):
                m = paired_delta(records.get(r.name, []), records.get(vs, []), key, task=t)
                pa, pb = r.paper.get(f"{t}_{pk}"), by[vs].paper.get(f"{t}_{pk}")
                paper = f" ({pa - pb:+.1f})" if pa is not None and pb is not None else ""
                cells.append(delta_cell(m) + paper)
        lines.append(f"| {r.name} | {vs} | " + " | ".join(cells) + " |")
    if controls:
        lines += table("Controls (not in the paper): the model's row minus the control on the episodes both "
                       "finished; ▲ where Where2Imagine beats the control with a CI that excludes 0. If it does not, "
                       "what helps is not what the model learned from the view:", "control")
        for model_row, c in controls:
            cells = [delta_cell(paired_delta(records.get(model_row, []), records.get(c.name, []), key, task=t))
                     for t, _ in tasks for key in ("success", "spl")]
            lines.append(f"| {model_row} | {c.name} | " + " | ".join(cells) + " |")
    return lines


PAPER_THRESHOLDS_TEXT = {"uniform": "0.8/0.8/0.8", "global": "0.8/0.73/0.6", "incremental": "0.8/0.73/0.6"}


def row_label(row: Row, spec: dict | None) -> str:
    """The row's label with the memory thresholds it really ran with: a row run with
    ``--memory-thresholds`` must not carry the paper's 0.8/0.73/0.6 in its name."""
    spec = spec or {}
    text = spec.get("memory_thresholds")
    mem = spec.get("memory")
    if not text or mem not in PAPER_THRESHOLDS_TEXT:
        return row.label
    from imaginenav_eval.agent.memory import parse_thresholds

    r, m, d = (f"{v:.3f}" for v in parse_thresholds(text).values())
    ours = f"{r}/{r}/{r}" if mem == "uniform" else f"{r}/{m}/{d}"
    paper = PAPER_THRESHOLDS_TEXT[mem]
    if paper in row.label:
        return row.label.replace(paper, ours) + " (--memory-thresholds)"
    return f"{row.label} (thresholds {ours})"


def _distance_note(row: Row, summary) -> str:
    """`` (1.62 m)`` for a uniform-w2i row: the distance its checkpoint gave it."""
    spec = summary.get("spec") or {}
    if spec.get("imagination") != "uniform-w2i" or not spec.get("w2i"):
        return ""
    from imaginenav_eval.evaluation.run_config import check_predicted_distance

    try:
        return f" ({check_predicted_distance(spec['w2i']):.2f} m)"
    except UserError:
        return ""


def _keyframes_text(summary) -> str:
    kf = summary["extras"].get("keyframes_mean")
    return f"{kf:.1f}" if isinstance(kf, (int, float)) else "–"


def ablation_markdown(preset: str, results, records: dict | None = None) -> str:
    from imaginenav_eval.evaluation.results import privileged_line

    lines = [f"# Ablation `{preset}`", ""]
    counts = []
    for t, name in (("objectnav", "ObjectNav"), ("insinav", "InsINav")):
        ns = sorted({s["per_task"][t]["episodes"] for _, s in results if t in s["per_task"]})
        if ns:
            counts.append(f"{name} {'/'.join(map(str, ns))}")
    lines.append("Ours: percent with 95 % bootstrap CIs, every row on the same episodes "
                 f"({', '.join(counts) or 'none'} finished); the paper's HM3D numbers in parentheses.")
    lines.append("")
    if preset == "table2":
        lines.append("| row | imagination / Where2Imagine / NVS / memory | ObjectNav SR | ObjectNav SPL | InsINav SR | "
                     "InsINav SPL | privileged |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- |")
        for k, (r, s) in enumerate(results, 1):
            p = {key: f" ({v})" for key, v in r.paper.items()}  # controls: no paper number
            lines.append(f"| {k} {r.name} | {row_label(r, s.get('spec'))}{_distance_note(r, s)} | "
                         f"{_cell(s, 'objectnav', 'success')}{p.get('objectnav_sr', '')} | "
                         f"{_cell(s, 'objectnav', 'spl')}{p.get('objectnav_spl', '')} | "
                         f"{_cell(s, 'insinav', 'success')}{p.get('insinav_sr', '')} | "
                         f"{_cell(s, 'insinav', 'spl')}{p.get('insinav_spl', '')} | "
                         f"{privileged_line(s['privileged'])} |")
    else:
        tasks = _tasks(preset, results)
        head = " | ".join(f"{n} SR{' (paper)' if t == 'objectnav' else ''} | "
                          f"{n} SPL{' (paper)' if t == 'objectnav' else ''}"
                          for t, n in tasks)
        lines.append(f"| memory | avg. keyframes (paper) | {head} | privileged |")
        lines.append("| --- | --- | " + " | ".join("---" for _ in range(2 * len(tasks))) + " | --- |")
        for r, s in results:
            p = r.paper
            kf = _keyframes_text(s)
            cells = []
            for t, _ in tasks:  # the paper's memory table has ObjectNav numbers only
                sr, spl = (f" ({p['objectnav_sr']})", f" ({p['objectnav_spl']})") if t == "objectnav" else ("", "")
                cells += [f"{_cell(s, t, 'success')}{sr}", f"{_cell(s, t, 'spl')}{spl}"]
            lines.append(f"| {row_label(r, s.get('spec'))} | {kf} ({p['keyframes'] if p['keyframes'] else '–'}) | "
                         + " | ".join(cells) + f" | {privileged_line(s['privileged'])} |")
    if records:
        lines += paired_markdown(preset, results, records)
    incomplete = [r.name for r, s in results if not s["complete"]]
    if incomplete:
        lines += ["", f"INCOMPLETE rows (rerun the same command to continue): {', '.join(incomplete)}"]
    stale = [(r.name, s["stale_accepted"]) for r, s in results if s.get("stale_accepted")]
    if stale:
        from imaginenav_eval.evaluation.provenance import stale_text

        lines += ["", "STALE rows (results of other code/checkpoints, kept with --accept-stale): "
                  + "; ".join(f"{name}: {stale_text(recs)}" for name, recs in stale)]
    lines += ["", "Each row is a run folder in `rows/` (results.jsonl, summary.md, maps); compare any two with "
                  "`imaginenav eval compare rows/A rows/B`.", ""]
    return "\n".join(lines)


def ablation_chart(preset: str, results, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = [t for t, _ in _tasks(preset, results)]
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4.2), squeeze=False)
    for ax, t in zip(axes[0], tasks):
        xs = np.arange(len(results))
        ours, lo, hi, paper = [], [], [], []
        for r, s in results:
            m = s["per_task"].get(t, {}).get("success")
            ours.append(100 * m["mean"] if m else 0)
            lo.append(100 * (m["mean"] - m["ci_low"]) if m else 0)
            hi.append(100 * (m["ci_high"] - m["mean"]) if m else 0)
            paper.append(r.paper.get(f"{t}_sr"))
        ax.bar(xs - 0.2, ours, 0.4, yerr=[lo, hi], capsize=3, label="ours (95 % CI)")
        if any(v is not None for v in paper):
            ax.bar(xs + 0.2, [np.nan if v is None else v for v in paper], 0.4, label="paper (HM3D)", color="tab:gray")
        else:  # the paper's memory table has no InsINav column
            ax.set_title("(the paper gives no numbers here)", fontsize=7)
        if preset == "memory":  # the memory table's other axis: how many keyframes each row kept
            for x, (r, s), y, e in zip(xs, results, ours, hi):
                pk = r.paper.get("keyframes")
                text = _keyframes_text(s) + (f"\n({pk})" if pk else "")
                ax.text(x - 0.2, min(y + e + 1.5, 92), text, ha="center", va="bottom", fontsize=6.5)
            ax.set_xlabel("numbers above the bars: avg. keyframes (paper's in parentheses)", fontsize=7)
        ax.set_xticks(xs, [r.name for r, _ in results], rotation=35, ha="right", fontsize=7)
        ax.set_ylabel(f"{t} SR (%)")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=8, loc="upper left")
    thr = next((s.get("spec", {}).get("memory_thresholds") for _, s in results
                if s.get("spec", {}).get("memory_thresholds")), None)
    fig.suptitle(f"ablation {preset}" + (f" (--memory-thresholds {thr})" if thr else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
