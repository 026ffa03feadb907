"""``imaginenav eval ablation --preset horizon``: the paper's imagination-horizon study (T = 8…15).

For every T the study

1. rebuilds the (O_t, P_t+T) pairs from the same demonstrations with ``build-dataset --horizon T``
   (``OUT/pairs/T<T>``),
2. retrains Where2Imagine on them from scratch with the same settings and seed (``OUT/w2i/T<T>``),
3. evaluates the memory-free framework with real panoramic views — ``--imagination where2imagine
   --nvs oracle --memory none``, as the paper's section on the Where2Imagine module does — with the
   T-step rule at the same T (``--cycle-steps T``: a sub-goal gets T steps) on the chosen episodes
   (``OUT/rows/T<T>``, an ordinary resumable run folder; every T on the same episodes).

``OUT/horizon.md`` tables SR / SPL (95 % CIs) and the Where2Imagine val MAE against T, with the paper's
finding beside it (its figure has no printed numbers: best SR and SPL at T = 11), and
``OUT/horizon.png`` plots them. Every stage is an ordinary ``imaginenav`` command (listed in the
report); a stage whose folder holds its card and was made by the same command, the same code and
(the pairs) the same demonstrations is reused, so an interrupted study resumes; a stage other code
made is redone with everything after it, and so is an eval row whose episodes other code or another
checkpoint made (:mod:`imaginenav_eval.evaluation.provenance`; the log line and the report say so).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

from imaginenav_data.errors import UserError
from imaginenav_eval.studies.stages import redone, reusable, run_stage

PAPER_BEST_T = 11


def parse_horizons(text: str) -> list[int]:
    """``"8..15"`` or ``"8,11,15"`` -> sorted distinct horizons (each 1..100)."""
    import re

    t = text.strip()
    m = re.fullmatch(r"(\d+)\s*\.\.\s*(\d+)", t)
    if m:
        a, b = int(m.group(1)), int(m.group(2))
        if a > b:
            raise UserError(f"--horizons {text!r}: the range runs backwards ({a} > {b})")
        vals = list(range(a, b + 1))
    elif re.fullmatch(r"\d+(\s*,\s*\d+)*", t):
        vals = sorted({int(v) for v in t.split(",")})
    else:
        raise UserError(f"--horizons {text!r}: expected A..B or a comma list, e.g. 8..15 or 8,11,15")
    bad = [v for v in vals if not 1 <= v <= 100]
    if bad:
        raise UserError(f"--horizons {text!r}: T={bad[0]} is outside 1..100")
    return vals


@dataclasses.dataclass(frozen=True)
class HorizonOptions:
    demos: str
    horizons: tuple[int, ...]
    pair_size: int = 128
    w2i_epochs: int = 6
    w2i_image_size: int = 64
    w2i_batch_size: int = 64
    seed: int = 0


def _train_pairs(pairs: Path) -> int | None:
    try:
        return int(json.loads((pairs / "card.json").read_text())["counts"]["kept"]["train"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _stages(out: Path, s: HorizonOptions, T: int, workers: int) -> list[tuple[str, Path, object]]:
    """(name, folder, argv) per stage; the train stage's argv is a function of the built pairs (the batch
    size is capped at the number of train pairs, which a longer T makes fewer)."""
    pairs, w2i = out / "pairs" / f"T{T}", out / "w2i" / f"T{T}"

    def train_argv() -> list[str]:
        n = _train_pairs(pairs)
        batch = s.w2i_batch_size if n is None else max(1, min(s.w2i_batch_size, n))
        return ["train", "where2imagine", "--data", str(pairs), "--out", str(w2i), "--epochs", str(s.w2i_epochs),
                "--image-size", str(s.w2i_image_size), "--batch-size", str(batch), "--seed", str(s.seed),
                "--workers", "0", "--device", "cpu"]

    return [
        (f"pairs T={T}", pairs, ["build-dataset", s.demos, "--out", str(pairs), "--horizon", str(T), "--image-size",
                                 str(s.pair_size), "-j", str(workers)]),
        (f"train T={T}", w2i, train_argv),
    ]


def _val_mae(w2i_dir: Path) -> dict | None:
    """The best epoch's val MAE (dx, dy m; dtheta deg) from the training run's metrics.csv."""
    import csv

    p = w2i_dir / "metrics.csv"
    if not p.exists():
        return None
    rows = list(csv.DictReader(p.open()))
    rows = [r for r in rows if r.get("val_mse") not in (None, "")]
    if not rows:
        return None
    best = min(rows, key=lambda r: float(r["val_mse"]))
    out = {"epoch": int(float(best.get("epoch", 0))), "val_mse": float(best["val_mse"])}
    for k in ("val_mae_dx_m", "val_mae_dy_m", "val_mae_dtheta_deg", "baseline_mae_dx_m"):
        if best.get(k) not in (None, ""):
            out[k] = float(best[k])
    return out


def run_horizon(out, settings: HorizonOptions, base_spec, episodes, source, indices, *, size: int,
                max_steps: int, workers: int, overwrite: bool, progress: bool, run_command,
                noise: dict | None = None) -> dict:
    """Run the study into ``out`` (resuming; its stages through ``run_command(argv)``, the CLI's app); returns
    ``{"rows": [(T, summary)], "markdown": md}``."""
    from imaginenav_data.cards import make_card, write_json
    from imaginenav_eval.evaluation.run_config import RunOptions, validate_spec
    from imaginenav_eval.evaluation.runner import run_eval

    # absolute paths in every stage's command, so that a rerun from another folder, or with relative
    # instead of absolute paths, recognises its finished stages (it redid them)
    out = Path(out).resolve()
    settings = dataclasses.replace(settings, demos=str(Path(settings.demos).resolve()))
    demos = Path(settings.demos)
    if not demos.exists():
        raise UserError(f"--demos {demos}: no such file or folder (the demonstrations to rebuild the pairs from, "
                        "e.g. runs/quickstart/demos)")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder")
    marker = out / "horizon.json"
    if out.exists() and overwrite:
        shutil.rmtree(out)
    elif out.exists() and any(out.iterdir()) and not marker.exists():
        raise UserError(f"{out}: exists and is not a horizon-study folder (pass --overwrite to replace it)")
    specs = {}
    for T in settings.horizons:
        spec = dataclasses.replace(base_spec, imagination="where2imagine", nvs="oracle", memory="none",
                                   w2i=str(out / "w2i" / f"T{T}"), cycle_steps=T)
        # the checkpoint is made by the study itself: check every other option before anything starts
        validate_spec(dataclasses.replace(spec, imagination="uniform", w2i=None))
        specs[T] = spec
    out.mkdir(parents=True, exist_ok=True)
    state = {}
    if marker.exists():
        try:
            state = json.loads(marker.read_text())
        except (OSError, ValueError):
            state = {}
    finished = dict(state.get("finished", {}))
    made_by = dict(state.get("provenance", {}))  # stage -> the code (and the demos) that made it

    def save_state():
        write_json(marker, {"settings": dataclasses.asdict(settings), "finished": finished, "provenance": made_by})

    save_state()
    from imaginenav_eval.evaluation.provenance import code_provenance, tree_fingerprint
    from imaginenav_eval.evaluation.run_folder import stale_results

    code = code_provenance()
    # the pairs are built from --demos: recollected demonstrations in the same folder make them stale
    with_demos = {**code, "inputs": {"--demos": {"file": str(demos), "sha256": tree_fingerprint(demos)}}}
    log, results = [], []
    for T in settings.horizons:
        stages = _stages(out, settings, T, workers)
        retrained = False
        for k, (name, folder, argv) in enumerate(stages):
            argv = argv() if callable(argv) else argv
            current = with_demos if k == 0 else code
            ok, stale = reusable(name, folder, argv, finished, made_by, current)
            if ok and not retrained:
                log.append((name, folder, argv, "reused", 0.0))
                continue
            if stale:
                print(f"horizon: {name}: made by other code or demos ({stale}): redoing it", flush=True)
            if folder.exists():  # interrupted, other settings or other code: redo it and what depends on it
                shutil.rmtree(folder)
            for _n, later, _a in stages[k + 1:]:
                finished.pop(_n, None)
                made_by.pop(_n, None)
                if later.exists():
                    shutil.rmtree(later)
            t0 = time.perf_counter()
            run_stage(run_command, argv, name, who="horizon")
            finished[name] = argv
            made_by[name] = current
            save_state()
            retrained = True
            log.append((name, folder, argv, redone(stale), time.perf_counter() - t0))
        row = out / "rows" / f"T{T}"
        if retrained and row.exists():  # evaluated with an older checkpoint
            shutil.rmtree(row)
        if progress:
            print(f"ablation horizon: T={T}")
        validate_spec(specs[T])
        cfg = RunOptions(spec=specs[T].to_json(), source=source, size=size, max_steps=max_steps, noise=noise)
        stale = stale_results(row, cfg) if (row / "config.json").exists() else None
        stale = "; ".join(stale[2]) if stale and stale[1] else None
        if stale:  # the same options, but other code or another checkpoint behind them
            print(f"horizon: eval T={T}: made by other code/checkpoints ({stale}): redoing it", flush=True)
            shutil.rmtree(row)
        t0 = time.perf_counter()
        res = run_eval(row, cfg, episodes, indices, workers=workers, progress=progress, maps=3)
        log.append((f"eval T={T}", row, ["eval", "(the study's episodes)", "--imagination", "where2imagine", "--nvs",
                                          "oracle", "--memory", "none", "--w2i", specs[T].w2i, "--cycle-steps", str(T),
                                          "--out", str(row)], redone(stale) if res.ran else "reused",
                    time.perf_counter() - t0))
        results.append((T, res.summary, _val_mae(out / "w2i" / f"T{T}")))
    md = horizon_markdown(results, settings, log)
    (out / "horizon.md").write_text(md)
    horizon_chart(results, out / "horizon.png")
    write_json(out / "card.json", make_card(
        "eval-ablation", config={"preset": "horizon", "settings": dataclasses.asdict(settings),
                                 "base_spec": base_spec.to_json(), "source": source, "size": size,
                                 "max_steps": max_steps},
        rows={f"T{T}": {"episodes": s["episodes"], "privileged": s["privileged"], "w2i_val": v}
              for T, s, v in results},
        stages=[{"stage": n, "folder": str(f), "command": "imaginenav " + " ".join(a), "status": st,
                 "seconds": round(sec, 1)} for n, f, a, st, sec in log]))
    return {"rows": [(T, s) for T, s, _ in results], "markdown": md}


def horizon_markdown(results, settings: HorizonOptions, log) -> str:
    from imaginenav_eval.evaluation.results import privileged_line

    def cell(s, key):
        m = s["overall"].get(key)
        if not m:
            return "–"
        return f"{100 * m['mean']:.1f} [{100 * m['ci_low']:.1f}, {100 * m['ci_high']:.1f}]"

    n = sorted({s["episodes"]["finished"] for _, s, _ in results})
    lines = ["# Ablation `horizon` (imagination horizon T)", "",
             f"For each T: pairs rebuilt from `{settings.demos}` with `--horizon T`, Where2Imagine retrained "
             f"({settings.w2i_epochs} epochs at {settings.w2i_image_size} px, seed {settings.seed}), then the "
             "memory-free framework with real panoramic views (`--nvs oracle --memory none`) and the T-step rule "
             f"at T. Every T on the same episodes ({'/'.join(map(str, n))} finished). Ours: percent with 95 % "
             f"bootstrap CIs. The paper (HM3D ObjectNav, its figure): best SR and SPL at T = {PAPER_BEST_T}.", "",
             "| T | pairs (train/val) | W2I val MAE Δx / Δy (m) / Δθ (°) | SR | SPL | privileged |",
             "| ---: | --- | --- | --- | --- | --- |"]
    for T, s, v in results:
        pairs = _pair_counts(T, log)
        mae = "–"
        if v and all(k in v for k in ("val_mae_dx_m", "val_mae_dy_m", "val_mae_dtheta_deg")):
            mae = f"{v['val_mae_dx_m']:.3f} / {v['val_mae_dy_m']:.3f} / {v['val_mae_dtheta_deg']:.1f}"
        lines.append(f"| {T}{' (paper best)' if T == PAPER_BEST_T else ''} | {pairs} | {mae} | {cell(s, 'success')} | "
                     f"{cell(s, 'spl')} | {privileged_line(s['privileged'])} |")
    incomplete = [f"T{T}" for T, s, _ in results if not s["complete"]]
    if incomplete:
        lines += ["", f"INCOMPLETE rows (rerun the same command to continue): {', '.join(incomplete)}"]
    lines += ["", "![horizon](horizon.png)", "", "## Stages", "", "| stage | status | seconds | command |",
              "| --- | --- | ---: | --- |"]
    for name, _f, a, st, sec in log:
        lines.append(f"| {name} | {st} | {sec:.0f} | `imaginenav {' '.join(a)}` |")
    lines.append("")
    return "\n".join(lines)


def _pair_counts(T: int, log) -> str:
    for name, folder, _a, _st, _sec in log:
        if name == f"pairs T={T}":
            try:
                card = json.loads((Path(folder) / "card.json").read_text())
            except (OSError, ValueError):
                return "–"
            kept = (card.get("counts") or {}).get("kept") or {}
            return f"{kept.get('train', '–')} / {kept.get('val', '–')}"
    return "–"


def horizon_chart(results, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    Ts = [T for T, _, _ in results]
    for key, label, mk in (("success", "SR", "o"), ("spl", "SPL", "s")):
        ms = [s["overall"].get(key) or {"mean": 0, "ci_low": 0, "ci_high": 0} for _, s, _ in results]
        ax.errorbar(Ts, [100 * m["mean"] for m in ms],
                    yerr=[[100 * (m["mean"] - m["ci_low"]) for m in ms],
                          [100 * (m["ci_high"] - m["mean"]) for m in ms]],
                    marker=mk, capsize=3, label=f"ours {label} (95 % CI)")
    ax.axvline(PAPER_BEST_T, color="gray", ls="--", lw=1, label=f"paper's best T = {PAPER_BEST_T}")
    ax.set_xlabel("imagination horizon T (steps)")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_xticks(Ts)
    ax.legend(fontsize=8)
    ax.set_title("horizon study: memory-free framework, real panoramic views", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
