"""``imaginenav eval perception``: a trained segmenter on fresh labelled frames of unseen houses.

Frames are recorded in memory by the ``collect-frames`` recorder (same sources, seeded) in the
split's houses. Reported, over the non-ignored pixels of all frames:

* per-class IoU and the mean IoU over the 6 ObjectNav categories (the issue's headline), pixel
  accuracy, the confusion matrix (``confusion.png``, rows = truth, normalised per row);
* a frame-level detector per goal category ``c``: *in view* when the truth has at least
  ``truth_pixels`` pixels of ``c`` with a measured depth (the semantic detector's rule of
  ``imaginenav_eval.agent.detector``: 50 pixels at 128x128, scaled with the image area); *detected*
  when the prediction has at least ``min_pixels`` pixels of ``c`` with a measured depth whose mean
  softmax probability is at least ``min_confidence``. Precision, recall and the false-alarm rate
  (detections in frames without ``c`` in view) are pooled over the 6 categories and given per
  category;
* 95 % percentile-bootstrap CIs, resampling houses (frames of one house are correlated), seeded.

Writes ``summary.json`` (the card), ``summary.md``, ``confusion.png`` and ``examples.png``
(image | truth | prediction).

``tune=True`` (``eval perception --tune``, meant for ``--split grid-train``: the rule is chosen on
training houses, evaluated on others) also chooses the learned detector's rule on these frames:
every (pixels at 128x128 in :data:`TUNE_PIXELS_128`, confidence in :data:`TUNE_CONFIDENCE`) pair is
scored on the same predictions; the chosen one has the highest recall among those whose
false-alarm rate is at most ``max_false_alarms`` (default :data:`TUNE_MAX_FALSE_ALARMS`, 0.5 % of the
frames without the category in view: stricter than the issue's 2 % frame-level target because the
agent runs the detector on every one of its ~300 frames per episode, and one false alarm near the
wrong object can end the episode with a STOP there, while a missed frame costs a step or two), ties
to the higher precision, then the larger pixel count and confidence; with none under that rate, the
lowest false-alarm rate. Written to
``rule.json`` (``--perception-rule`` reads it) with the whole grid; the summary's detector section
reports the chosen rule.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.sim import DEPTH_RANGE

FAR = DEPTH_RANGE[1] - 1e-4  # depth at the far clip reads "at least this far": not a measured pixel
DETECTOR_PIXELS_128 = 50  # the semantic detector's min_pixels, at the agent's 128x128 frames
N_BOOT = 1000
TUNE_PIXELS_128 = (10, 25, 50, 100, 200)
TUNE_CONFIDENCE = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
TUNE_MAX_FALSE_ALARMS = 0.005


def tune_rule(truth_in, pred_n, pred_conf, size: int, max_false_alarms: float = TUNE_MAX_FALSE_ALARMS) -> dict:
    """The detector rule chosen on (frame, category) arrays: ``truth_in`` bool, ``pred_n`` predicted pixels with
    measured depth, ``pred_conf`` their mean softmax (see the module docstring). Returns ``{"min_pixels_128",
    "min_confidence", "chosen": {...rates}, "grid": [...]}``."""
    grid = []
    for px in TUNE_PIXELS_128:
        need = max(1, int(round(px * size * size / (128 * 128))))
        for conf in TUNE_CONFIDENCE:
            pred = (pred_n >= need) & (pred_conf >= conf)
            c = _detector_counts(truth_in, pred)
            grid.append({"min_pixels_128": px, "min_pixels": need, "min_confidence": conf,
                         **{k: _num(v) for k, v in _rates(c).items()}, **c})

    def val(r, k):
        return -1.0 if r[k] is None else r[k]

    ok = [r for r in grid if r["false_alarm_rate"] is not None and r["false_alarm_rate"] <= max_false_alarms]
    if ok:
        best = max(ok, key=lambda r: (val(r, "recall"), val(r, "precision"), r["min_pixels_128"], r["min_confidence"]))
        why = f"highest recall with false alarms <= {100 * max_false_alarms:g} % of frames without the category"
    else:
        best = min(grid, key=lambda r: (2.0 if r["false_alarm_rate"] is None else r["false_alarm_rate"],
                                        -val(r, "recall")))
        why = f"no rule kept false alarms <= {100 * max_false_alarms:g} %: the lowest false-alarm rate"
    return {"min_pixels_128": best["min_pixels_128"], "min_confidence": best["min_confidence"], "why": why,
            "chosen": best, "grid": grid}


def _scaled_pixels(size: int) -> int:
    return max(1, int(round(DETECTOR_PIXELS_128 * size * size / (128 * 128))))


def _detector_counts(frame_truth, frame_pred, sel=None) -> dict:
    """Pooled TP/FP/FN/TN over (frame, category) pairs; ``sel`` resamples frames."""
    t, p = (frame_truth, frame_pred) if sel is None else (frame_truth[sel], frame_pred[sel])
    tp = int((t & p).sum())
    fp = int((~t & p).sum())
    fn = int((t & ~p).sum())
    tn = int((~t & ~p).sum())
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn}


def _rates(c: dict) -> dict:
    def div(a, b):
        return a / b if b else math.nan

    return {"precision": div(c["tp"], c["tp"] + c["fp"]), "recall": div(c["tp"], c["tp"] + c["fn"]),
            "false_alarm_rate": div(c["fp"], c["fp"] + c["tn"])}


def evaluate_perception(ckpt, out, *, split: str = "grid-val", seeds=None, frames: int = 500,
                        frames_per_house: int = 25, size: int = 128, warp_fraction: float = 0.2,
                        demo_fraction: float = 0.4, seed: int = 0, min_pixels: int | None = None,
                        min_confidence: float = 0.5, batch: int = 32, device: str = "cpu", workers: int = 1,
                        overwrite: bool = False, progress: bool = True, tune: bool = False,
                        max_false_alarms: float = TUNE_MAX_FALSE_ALARMS) -> dict:
    """Evaluate the segmenter checkpoint ``ckpt`` on fresh frames of ``split``; returns the summary card."""
    import torch

    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_data.frames import IGNORE_INDEX
    from imaginenav_eval.demonstrators.frames import FrameOptions, record_frames
    from imaginenav_eval.evaluation.splits import load_split
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES, PERCEPTION_CLASSES
    from imaginenav_train.perception import SegmenterRunner, confusion, example_panel, iou_from_confusion

    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
    if not (math.isfinite(min_confidence) and 0.0 <= min_confidence <= 1.0):
        raise UserError(f"--min-confidence {min_confidence}: must be in [0, 1]")
    if min_pixels is not None and min_pixels < 1:
        raise UserError(f"--min-pixels {min_pixels}: must be at least 1")
    if batch < 1:
        raise UserError(f"--batch {batch}: must be at least 1")
    if not (math.isfinite(max_false_alarms) and 0.0 <= max_false_alarms <= 1.0):
        raise UserError(f"--max-false-alarms {max_false_alarms}: must be in [0, 1]")
    cfg = FrameOptions(frames=frames, frames_per_house=frames_per_house, size=size, warp_fraction=warp_fraction,
                       demo_fraction=demo_fraction, seed=seed)
    cfg.validate()
    sp = load_split(split)
    sp.require_standard("eval perception")
    house_seeds = list(seeds) if seeds is not None else sp.seeds
    if seeds is not None:
        outside = sorted(set(seeds) - set(sp.seeds))
        if outside:
            raise UserError(f"--seeds: house {outside[0]} is not in the split {sp.name}")
    seg = SegmenterRunner.from_checkpoint(ckpt, device=device)
    ckpt_path = Path(ckpt)
    if list(seg.classes) != list(PERCEPTION_CLASSES):
        raise UserError(f"{ckpt_path}: the checkpoint's classes ({len(seg.classes)}: {', '.join(seg.classes[:4])}, "
                        f"...) differ from the simulator's perception classes ({len(PERCEPTION_CLASSES)})")
    truth_px = _scaled_pixels(size)
    pred_px = truth_px if min_pixels is None else int(min_pixels)
    k = len(PERCEPTION_CLASSES)
    goals = [PERCEPTION_CLASSES.index(c) for c in GOAL_CATEGORIES]

    t0 = time.perf_counter()
    fr = record_frames(cfg, house_seeds, workers=workers, progress=progress, desc=f"frames ({sp.name})")
    t_rec = time.perf_counter() - t0
    cms = []  # per frame (K, K): kept to bootstrap by house
    truth_in = np.zeros((len(fr), len(goals)), bool)
    pred_n = np.zeros((len(fr), len(goals)), np.int64)
    pred_conf = np.zeros((len(fr), len(goals)), np.float64)
    preds = []
    t1 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=len(fr), desc="segment", unit="frame", disable=not progress)
    for b0 in range(0, len(fr), batch):
        chunk = fr[b0:b0 + batch]
        rgb = np.stack([f["rgb"] for f in chunk])
        depth = np.stack([f["depth"] for f in chunk])
        with torch.inference_mode():
            lab, conf = seg.predict(rgb, depth)
        for j, f in enumerate(chunk):
            i = b0 + j
            truth = f["label"]
            cms.append(confusion(lab[j], truth, k, IGNORE_INDEX))
            measured = (f["depth"] > 0) & (f["depth"] < FAR) & (truth != IGNORE_INDEX)
            for g, c in enumerate(goals):
                truth_in[i, g] = int(((truth == c) & measured).sum()) >= truth_px
                m = (lab[j] == c) & measured
                n = int(m.sum())
                pred_n[i, g] = n
                pred_conf[i, g] = float(conf[j][m].mean()) if n else 0.0
            preds.append(lab[j].astype(np.uint8))
        bar.update(len(chunk))
    bar.close()
    t_seg = time.perf_counter() - t1
    tuned = tune_rule(truth_in, pred_n, pred_conf, size, max_false_alarms) if tune else None
    if tuned is not None:  # the detector section reports the chosen rule
        pred_px, min_confidence = tuned["chosen"]["min_pixels"], tuned["min_confidence"]
    pred_in = (pred_n >= pred_px) & (pred_conf >= min_confidence)
    cms = np.stack(cms)
    cm = cms.sum(0)
    iou = iou_from_confusion(cm)
    goal_iou = iou[goals]
    miou = float(np.nanmean(goal_iou)) if np.isfinite(goal_iou).any() else math.nan
    det_counts = _detector_counts(truth_in, pred_in)
    det = _rates(det_counts)
    per_cat = {}
    for g, c in enumerate(GOAL_CATEGORIES):
        cc = _detector_counts(truth_in[:, g], pred_in[:, g])
        per_cat[c] = {"iou": _num(goal_iou[g]), **{k2: _num(v) for k2, v in _rates(cc).items()}, **cc}

    # bootstrap over houses
    houses = np.array([f["scene_id"] for f in fr])
    uniq = sorted(set(houses))
    by_house = [np.flatnonzero(houses == h) for h in uniq]
    rng = np.random.default_rng(seed)
    boot = {"goal_miou": [], "precision": [], "recall": [], "false_alarm_rate": []}
    boot_iou = []
    for _ in range(N_BOOT):
        pick = rng.integers(len(uniq), size=len(uniq))
        sel = np.concatenate([by_house[i] for i in pick])
        bi = iou_from_confusion(cms[sel].sum(0))
        boot_iou.append(bi)
        bg = bi[goals]
        boot["goal_miou"].append(float(np.nanmean(bg)) if np.isfinite(bg).any() else math.nan)
        r = _rates(_detector_counts(truth_in, pred_in, sel))
        for key in ("precision", "recall", "false_alarm_rate"):
            boot[key].append(r[key])

    def ci(vals):
        v = np.asarray(vals, np.float64)
        v = v[np.isfinite(v)]
        return [float(np.quantile(v, 0.025)), float(np.quantile(v, 0.975))] if len(v) else [math.nan, math.nan]

    boot_iou = np.stack(boot_iou)
    per_class = {c: {"iou": _num(iou[i]), "ci95": ci(boot_iou[:, i]),
                     "pixels": int(cm[i].sum()), "predicted_pixels": int(cm[:, i].sum())}
                 for i, c in enumerate(PERCEPTION_CLASSES)}
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        _confusion_png(tmp / "confusion.png", cm, PERCEPTION_CLASSES)
        pick = _example_indices(fr, 8)
        example_panel(tmp / "examples.png", [fr[i]["rgb"] for i in pick], [fr[i]["label"] for i in pick],
                      [preds[i] for i in pick], k)
        card = make_card(
            "perception-eval", config={"ckpt": str(ckpt), "split": sp.name, "frames": dict(vars(cfg)),
                                       "min_pixels": pred_px, "min_confidence": min_confidence,
                                       "truth_pixels": truth_px, "bootstrap": {"resamples": N_BOOT, "seed": seed,
                                                                               "unit": "house"}},
            checkpoint={"classes": seg.classes, "arch": seg.config.get("arch"), "inputs": seg.config.get("inputs"),
                        "input_size": seg.input_size, "data": seg.config.get("data")},
            split=sp.name, houses=len(uniq), frames=len(fr),
            frames_by_source={s: sum(f["source"] == s for f in fr) for s in ("random", "demo", "warp")},
            goal_miou=_num(miou), goal_miou_ci95=ci(boot["goal_miou"]),
            pixel_accuracy=float(np.trace(cm) / max(cm.sum(), 1)),
            detector={"rule": f"in view: >= {truth_px} truth pixels with measured depth; detected: >= {pred_px} "
                              f"predicted pixels with measured depth, mean softmax >= {min_confidence}",
                      **{k2: _num(v) for k2, v in det.items()}, **det_counts,
                      "precision_ci95": ci(boot["precision"]), "recall_ci95": ci(boot["recall"]),
                      "false_alarm_rate_ci95": ci(boot["false_alarm_rate"]), "per_category": per_cat},
            per_class=per_class, confusion=cm.tolist(),
            seconds={"record": round(t_rec, 2), "segment": round(t_seg, 2)},
            segment_frames_per_s=round(len(fr) / max(t_seg, 1e-9), 2),
            files=["summary.json", "summary.md", "confusion.png", "examples.png"])
        if tuned is not None:
            card["files"].append("rule.json")
            card["tuned_rule"] = {k: tuned[k] for k in ("min_pixels_128", "min_confidence", "why")}
        write_json(tmp / "summary.json", card)
        (tmp / "summary.md").write_text(_markdown(card))
        if tuned is not None:
            write_json(tmp / "rule.json", {"min_pixels_128": tuned["min_pixels_128"],
                                           "min_confidence": tuned["min_confidence"], "why": tuned["why"],
                                           "chosen_on": {"split": sp.name, "frames": len(fr), "houses": len(uniq),
                                                         "ckpt": str(ckpt), "frame_size": size},
                                           "chosen": tuned["chosen"], "grid": tuned["grid"]})
    return card


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _example_indices(frames, n: int) -> list[int]:
    """Up to ``n`` frames, spread over the sources, preferring frames that show a goal category."""
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES, PERCEPTION_CLASSES

    goals = [PERCEPTION_CLASSES.index(c) for c in GOAL_CATEGORIES]
    out = []
    for src in ("random", "demo", "warp"):
        cand = [i for i, f in enumerate(frames) if f["source"] == src]
        cand.sort(key=lambda i: -int(np.isin(frames[i]["label"], goals).sum()))
        out += cand[: max(1, n // 3)]
    return out[:n]


def _confusion_png(path, cm: np.ndarray, classes) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = cm.sum(1, keepdims=True)
    norm = np.divide(cm, rows, out=np.zeros(cm.shape, np.float64), where=rows > 0)
    fig, ax = plt.subplots(figsize=(8, 7))
    im = ax.imshow(norm, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(len(classes)), classes, rotation=90, fontsize=7)
    ax.set_yticks(range(len(classes)), classes, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("truth")
    fig.colorbar(im, ax=ax, label="share of the truth row")
    ax.set_title("perception confusion (pixels, normalised per truth class)")
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)


def _markdown(card: dict) -> str:
    def pct(v):
        return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.1f}"

    def ci(c):
        return f"[{pct(c[0])}, {pct(c[1])}]"

    d = card["detector"]
    lines = [f"# Perception on {card['split']} ({card['frames']} frames, {card['houses']} unseen houses)", "",
             f"Checkpoint: `{card['config']['ckpt']}` ({card['checkpoint']['arch']}, {card['checkpoint']['inputs']}, "
             f"{card['checkpoint']['input_size']} px). Frames by source: {card['frames_by_source']}.", "",
             f"**Mean IoU over the 6 goal categories: {pct(card['goal_miou'])} {ci(card['goal_miou_ci95'])} %**, "
             f"pixel accuracy {pct(card['pixel_accuracy'])} %. 95 % bootstrap CIs over houses.", "",
             "| class | IoU % | 95 % CI | truth pixels |", "|---|---:|---:|---:|"]
    for c, v in card["per_class"].items():
        lines.append(f"| {c} | {pct(v['iou'])} | {ci(v['ci95'])} | {v['pixels']:,} |")
    lines += ["", f"Detector ({d['rule']}), pooled over the 6 categories, in %: precision {pct(d['precision'])} "
              f"{ci(d['precision_ci95'])}, recall {pct(d['recall'])} {ci(d['recall_ci95'])}, false-alarm rate "
              f"{pct(d['false_alarm_rate'])} {ci(d['false_alarm_rate_ci95'])} of frames without the category in "
              "view.", "", "| category | IoU % | precision % | recall % | false alarms % | in view |",
              "|---|---:|---:|---:|---:|---:|"]
    for c, v in d["per_category"].items():
        lines.append(f"| {c} | {pct(v['iou'])} | {pct(v['precision'])} | {pct(v['recall'])} | "
                     f"{pct(v['false_alarm_rate'])} | {v['tp'] + v['fn']} |")
    t = card.get("tuned_rule")
    if t:
        lines += ["", f"Tuned detector rule (rule.json, for `--perception-rule`): >= {t['min_pixels_128']:g} pixels at "
                  f"128x128, mean softmax >= {t['min_confidence']:g} ({t['why']})."]
    return "\n".join(lines) + "\n"
