"""``imaginenav quickstart --out runs/quickstart [--tiny]``: the whole pipeline at CPU size.

demos (human-like, grid-train) → build-dataset → train Where2Imagine; PointNav demos (shortest-path
with action noise) → train PointNav; then evaluate on a grid-val subset: the full framework (offline
planner, geometric controller) with ``oracle`` and with ``warp`` NVS, the no-imagination variant, and the
``random`` / ``fbe`` baselines where this installation has them → ``report.md`` with the table (95 %
CIs), a chart and episode maps.

Every stage is an ordinary ``imaginenav`` command writing its own folder under OUT, so each stays
reachable alone (the report lists the exact commands). A stage whose folder holds its ``card.json``
is finished and reused when the same command and the same code made it (``quickstart.json`` records
each stage's code digest, :mod:`imaginenav_eval.evaluation.provenance`); a stage other code made is redone, and
so is everything after it, and an eval stage whose episodes other code or checkpoints made is redone
too (the log line and the report say so). Eval stages resume. ``--overwrite`` redoes everything.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

from imaginenav_data.errors import UserError
from imaginenav_eval.studies.stages import redone, reusable, run_stage, stale_eval


@dataclasses.dataclass(frozen=True)
class QuickstartOptions:
    demos: int
    demo_size: int
    pair_size: int
    w2i_epochs: int
    w2i_input: int
    pointnav_demos: int
    pointnav_epochs: int
    eval_episodes: int
    eval_size: int
    max_steps: int


FULL = QuickstartOptions(demos=200, demo_size=128, pair_size=128, w2i_epochs=6, w2i_input=64, pointnav_demos=800,
             pointnav_epochs=6, eval_episodes=12, eval_size=128, max_steps=500)
TINY = QuickstartOptions(demos=20, demo_size=64, pair_size=64, w2i_epochs=1, w2i_input=32, pointnav_demos=16,
             pointnav_epochs=1, eval_episodes=2, eval_size=64, max_steps=40)


def baselines_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("imaginenav_eval.baselines") is not None


def plan(out: Path, s: QuickstartOptions, workers: int) -> tuple[list, list]:
    """(training stages, eval rows): each stage is (name, folder, argv)."""
    j = ["-j", str(workers)]
    train = [
        ("demos", out / "demos", ["collect-demos", "--out", str(out / "demos"), "-n", str(s.demos),
                                  "--episodes-per-house", str(max(2, min(10, s.demos // 5))), "--size",
                                  str(s.demo_size), *j, "--no-progress"]),
        ("where2imagine-pairs", out / "where2imagine-pairs",
         ["build-dataset", str(out / "demos"), "--out", str(out / "where2imagine-pairs"), "--image-size",
          str(s.pair_size), *j]),
        ("train-where2imagine", out / "where2imagine",
         ["train", "where2imagine", "--data", str(out / "where2imagine-pairs"), "--out", str(out / "where2imagine"),
          "--epochs", str(s.w2i_epochs), "--image-size", str(s.w2i_input), "--batch-size", str(min(64, s.demos)),
          "--workers", "0", "--device", "cpu"]),
        ("pointnav-demos", out / "pointnav-demos",
         ["collect-demos", "--demonstrator", "shortest-path", "--task", "pointnav", "--noise", "0.25", "-n",
          str(s.pointnav_demos), "--episodes-per-house", "2", "--size", str(s.demo_size), *j,
          "--out", str(out / "pointnav-demos"), "--no-progress"]),
        ("train-pointnav", out / "pointnav",
         ["train", "pointnav", "--data", str(out / "pointnav-demos"), "--out", str(out / "pointnav"), "--epochs",
          str(s.pointnav_epochs), "--device", "cpu", "--no-progress"]),
    ]
    common = ["--split", "grid-val", "--limit", str(s.eval_episodes), "--size", str(s.eval_size), "--max-steps",
              str(s.max_steps), *j, "--maps", "3", "--no-progress"]
    # The eval rows drive with the geometric controller (depth occupancy grid + local planner, no privileged
    # information): a PointNav policy trained in the quickstart's two minutes reaches too few waypoints to
    # compare planners with (its own SR/SPL is in the train-pointnav stage's card; `--controller learned`
    # runs it in the agent). Every row uses the same controller, so the rows differ only where the paper's do.
    ckpt = ["--w2i", str(out / "where2imagine"), "--controller", "geometric"]
    rows = [
        ("imaginenav-oracle-nvs", ["--agent", "imaginenav", "--nvs", "oracle", *ckpt]),
        ("imaginenav-warp-nvs", ["--agent", "imaginenav", "--nvs", "warp", *ckpt]),
        ("no-imagination", ["--agent", "imaginenav", "--imagination", "none", "--nvs", "oracle", "--memory", "none",
                            *ckpt]),
    ]
    if baselines_available():
        rows += [("random", ["--agent", "random"]), ("fbe", ["--agent", "fbe", "--controller", "geometric"])]
    evals = [(name, out / "eval" / name, ["eval", *common, *args, "--out", str(out / "eval" / name)])
             for name, args in rows]
    return train, evals


def run_quickstart(out, run_command, *, tiny: bool = False, workers: int = 2, overwrite: bool = False) -> Path:
    """Every stage through ``run_command(argv)`` (the CLI's app), then report.md."""
    from imaginenav_data.cards import make_card, write_json

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder")
    if out.exists() and overwrite:
        shutil.rmtree(out)
    elif out.exists() and any(out.iterdir()) and not (out / "quickstart.json").exists():
        raise UserError(f"{out}: exists and is not a quickstart folder (pass --overwrite to replace it)")
    sizes = TINY if tiny else FULL
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "quickstart.json"
    state = {}
    if state_path.exists():
        import json

        try:
            state = json.loads(state_path.read_text())
        except (OSError, ValueError):
            state = {}
    finished = dict(state.get("finished", {}))  # stage -> the command that made its folder
    made_by = dict(state.get("provenance", {}))  # stage -> the code that made it (provenance.code_provenance)

    def save_state():
        write_json(state_path, {"tiny": tiny, "sizes": dataclasses.asdict(sizes), "finished": finished,
                                "provenance": made_by})

    save_state()
    from imaginenav_eval.evaluation.provenance import code_provenance

    current = code_provenance()
    train, evals = plan(out, sizes, workers)
    log = []
    t_all = time.perf_counter()
    for name, folder, argv in train:
        ok, stale = reusable(name, folder, argv, finished, made_by, current)
        if ok:
            log.append((name, folder, argv, "reused", 0.0))
            continue
        if stale:
            print(f"quickstart: {name}: made by other code ({stale}): redoing it", flush=True)
        if folder.exists():  # interrupted, made with other settings (--tiny or not) or by other code: redo it
            shutil.rmtree(folder)
        for later, *_ in train[[n for n, *_ in train].index(name):]:
            finished.pop(later, None)  # what was built on it is stale
            made_by.pop(later, None)
        t0 = time.perf_counter()
        run_stage(run_command, argv, name)
        finished[name] = argv
        made_by[name] = current
        save_state()
        log.append((name, folder, argv, redone(stale), time.perf_counter() - t0))
    save_state()
    retrained = any(st != "reused" for *_, st, _ in log)
    for name, folder, argv in evals:
        if retrained and folder.exists():  # evaluated with older checkpoints
            shutil.rmtree(folder)
        stale = stale_eval(folder) if folder.exists() else None
        if stale:  # the same checkpoints' paths, but other code or other files behind them
            print(f"quickstart: eval {name}: made by other code/checkpoints ({stale}): redoing it", flush=True)
            shutil.rmtree(folder)
        done = (folder / "summary.json").exists() and _complete(folder)
        t0 = time.perf_counter()
        if not done:
            run_stage(run_command, argv, f"eval {name}")
        log.append((name, folder, argv, "reused" if done else redone(stale), time.perf_counter() - t0))
    total = time.perf_counter() - t_all
    report = write_report(out, log, evals, sizes, tiny, total)
    write_json(out / "card.json", make_card("quickstart", config={"tiny": tiny, "workers": workers,
                                                                  "sizes": dataclasses.asdict(sizes)},
                                            stages=[{"stage": n, "folder": str(f),
                                                     "command": "imaginenav " + " ".join(a),
                                                     "status": st, "seconds": round(sec, 1)}
                                                    for n, f, a, st, sec in log],
                                            seconds=round(total, 1), baselines=baselines_available()))
    return report


def _complete(folder: Path) -> bool:
    import json

    try:
        return bool(json.loads((folder / "summary.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def write_report(out: Path, log, evals, sizes: QuickstartOptions, tiny: bool, total: float) -> Path:
    from imaginenav_eval.evaluation.results import compare_markdown

    runs = [str(f) for _, f, _ in evals]
    lines = [f"# imaginenav quickstart{' (--tiny)' if tiny else ''}", "",
             f"{sizes.eval_episodes} grid-val episodes (spread over houses and both tasks), {sizes.eval_size}x"
             f"{sizes.eval_size} views, at most {sizes.max_steps} steps; offline planner (privileged semantics); "
             f"geometric controller in every row (the PointNav policy trained here on {sizes.pointnav_demos} "
             f"shortest-path demos is evaluated on its own in `pointnav/card.json`); Where2Imagine trained here on "
             f"the pairs of {sizes.demos} human-like demos ({sizes.w2i_epochs} epochs at {sizes.w2i_input} px)."
             + (" Tiny models and episodes: the numbers only show that the pipeline runs." if tiny else ""), ""]
    if not baselines_available():
        lines += ["The `random` and `fbe` baselines are not in this installation (imaginenav_eval.baselines), "
                  "so their rows are missing.", ""]
    lines.append(compare_markdown(runs, names=[n for n, _, _ in evals]))
    lines += ["", "![chart](quickstart.png)", ""]
    _chart(out / "quickstart.png", evals)
    for n, f, _ in evals[:2]:
        if (f / "maps.png").exists():
            lines += [f"Episodes of `{n}` (path blue, imagined options grey, chosen waypoints pink, memory "
                      "keyframes by tier):", "", f"![maps]({(f / 'maps.png').relative_to(out)})", ""]
    lines += ["## Stages", "", "| stage | folder | status | seconds | command |", "| --- | --- | --- | ---: | --- |"]
    for n, f, a, st, sec in log:
        lines.append(f"| {n} | `{Path(f).relative_to(out)}` | {st} | {sec:.0f} | `imaginenav {' '.join(a)}` |")
    lines += ["", f"Total {total / 60:.1f} min (stages that were reused cost nothing).", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _chart(path, evals) -> None:
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names, sums = [], []
    for n, f, _ in evals:
        p = Path(f) / "summary.json"
        if p.exists():
            names.append(n)
            sums.append(json.loads(p.read_text()))
    if not sums:
        return
    fig, ax = plt.subplots(figsize=(8, 4))
    xs = np.arange(len(names))
    for k, (key, label) in enumerate((("success", "SR"), ("spl", "SPL"), ("soft_spl", "SoftSPL"))):
        m = [s["overall"].get(key, {"mean": 0, "ci_low": 0, "ci_high": 0}) for s in sums]
        ax.bar(xs + (k - 1) * 0.27, [v["mean"] for v in m], 0.27,
               yerr=[[v["mean"] - v["ci_low"] for v in m], [v["ci_high"] - v["mean"] for v in m]], capsize=3,
               label=label)
    ax.set_xticks(xs, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("mean (95 % bootstrap CI)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
