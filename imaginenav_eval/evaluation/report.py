"""What a run folder shows: summary.json / summary.md, card.json, a summary chart and per-episode maps.

Per-episode maps (like the paper's Figs. 8 and 9) are drawn from the result lines alone: the path
the agent walked, each planning cycle's imagined options (thin) and the chosen waypoint (thick, with
its number), and the memory keyframes coloured by tier. The agent's trace arrives in the odometry
frame and is converted to the floor frame by the runner (``sim_bridge.odom_to_floor``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

TIER_COLORS = {  # RGB
    "recent": (0, 160, 60),
    "medium": (240, 150, 0),
    "distant": (150, 40, 200),
    "full": (90, 90, 90),
    "uniform": (0, 150, 170),
}
OPTION_COLOR = (150, 150, 150)
CHOICE_COLOR = (230, 0, 120)


def write_run_report(out, cfg, records: list[dict], *, total: int, errors: int, interrupted: bool, maps: int = 6,
                     timing: dict | None = None, stopped: str | None = None) -> dict:
    """Write summary.json, summary.md, card.json, summary.png and maps/ into ``out``; returns the summary."""
    from imaginenav_data.cards import make_card, write_json
    from imaginenav_eval.evaluation.results import summarize, summary_markdown

    out = Path(out)
    records = sorted(records, key=lambda r: r["index"])
    summary = summarize(records, spec=cfg.spec, total=total, errors=errors, interrupted=interrupted, stopped=stopped)
    noise = cfg.noise_options() if hasattr(cfg, "noise_options") else None
    if noise is not None:  # the simulator's noise: the label, and every setting
        summary["noise"] = noise.label()
        summary["noise_options"] = noise.to_json()
    if _precision(cfg.spec.get("w2i")) == "int8":  # `train quantize`'s run: named in every summary
        summary["w2i_precision"] = "int8"
    if _precision(cfg.spec.get("perception"), kind="perception") == "int8":  # the same for the segmenter
        summary["perception_precision"] = "int8"
    recorded = run_config_json(out)
    if recorded.get("stale_accepted"):  # episodes other code/checkpoints made, kept with --accept-stale
        summary["stale_accepted"] = recorded["stale_accepted"]
    write_json(out / "summary.json", summary)
    title = (f"imaginenav eval — {_source_text(cfg.source)}"
             + (f", shard {cfg.shard[0]}/{cfg.shard[1]}" if cfg.shard else ""))
    md = summary_markdown(summary, title=title)
    pictures = []
    if records:
        try:
            summary_chart(summary, out / "summary.png", title=title)
            pictures.append("summary.png")
        except Exception as exc:  # a picture must not cost the summary
            print(f"imaginenav: warning: summary chart not drawn ({type(exc).__name__}: {exc})")
        if maps > 0:
            drawn = episode_maps(records[:maps], out / "maps")
            if drawn:
                pictures.append("maps.png")
                md += "\n![summary](summary.png)\n\n![maps](maps.png)\n"
    tmp = out / ".summary.md.tmp"
    tmp.write_text(md)
    tmp.replace(out / "summary.md")
    timing = dict(timing or {})
    if timing.get("wall_s") and timing.get("episodes_run"):
        timing["episodes_per_minute"] = round(60.0 * timing["episodes_run"] / timing["wall_s"], 2)
    card = make_card("eval-run", config=cfg.to_json(), privileged=summary["privileged"],
                     **({"noise": summary["noise_options"]} if "noise_options" in summary else {}),
                     episodes=summary["episodes"], complete=summary["complete"],
                     headline={k: summary["overall"].get(k, {}).get("mean") for k in ("success", "spl", "soft_spl",
                                                                                      "distance_to_goal")},
                     timing=timing, provenance=recorded.get("provenance"),
                     **({"stale_accepted": summary["stale_accepted"]} if "stale_accepted" in summary else {}),
                     files=["config.json", "episodes.json.gz", "results.jsonl", "summary.json", "summary.md",
                            *pictures])
    write_json(out / "card.json", card)
    return summary


def _precision(ckpt, kind: str = "where2imagine") -> str | None:
    """The precision a Where2Imagine (or ``kind``) checkpoint's config records (fp32 when it records none; None
    when it cannot be read: the run's option checks already named that)."""
    if not ckpt:
        return None
    try:
        from imaginenav_train.checkpoints import read_checkpoint_meta

        return read_checkpoint_meta(ckpt, kind=kind)[1]["config"].get("precision", "fp32")
    except Exception:
        return None


def run_config_json(out) -> dict:
    """The run folder's config.json ({} when missing or unreadable)."""
    from imaginenav_eval.evaluation.run_folder import CONFIG

    try:
        return json.loads((Path(out) / CONFIG).read_text())
    except (OSError, ValueError):
        return {}


def _source_text(source: dict) -> str:
    if "split" in source:
        s = f"split {source['split']}"
    elif "seeds" in source:
        s = f"houses {source['seeds']}"
    else:
        s = Path(source.get("episodes_file", "?")).name
    return s + f", task {source.get('task', 'all')}"


# ====================================================================== chart


def summary_chart(summary: dict, path, title: str = "") -> Path:
    """SR / SPL / SoftSPL with 95 % CIs overall and per task, and SR per category."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from imaginenav_eval.evaluation.results import privileged_line

    sets = [("all", summary["overall"])] + list(summary["per_task"].items())
    keys = [("SR", "success"), ("SPL", "spl"), ("SoftSPL", "soft_spl")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 1.4]})
    ax = axes[0]
    w = 0.8 / len(sets)
    for j, (name, m) in enumerate(sets):
        xs = np.arange(len(keys)) + (j - (len(sets) - 1) / 2) * w
        means = [m[k]["mean"] for _, k in keys]
        lo = [m[k]["mean"] - m[k]["ci_low"] for _, k in keys]
        hi = [m[k]["ci_high"] - m[k]["mean"] for _, k in keys]
        ax.bar(xs, means, w, yerr=[lo, hi], capsize=3, label=f"{name} ({m['episodes']})")
    ax.set_xticks(np.arange(len(keys)), [k for k, _ in keys])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("mean (95 % bootstrap CI)")
    ax.legend(fontsize=8)
    ax = axes[1]
    cats = list(summary["per_category"].items())
    if cats:
        xs = np.arange(len(cats))
        means = [m["success"]["mean"] for _, m in cats]
        lo = [m["success"]["mean"] - m["success"]["ci_low"] for _, m in cats]
        hi = [m["success"]["ci_high"] - m["success"]["mean"] for _, m in cats]
        ax.bar(xs, means, 0.7, yerr=[lo, hi], capsize=3, color="tab:green")
        ax.set_xticks(xs, [f"{c}\n({m['episodes']})" for c, m in cats], rotation=60, fontsize=7, ha="right")
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("SR per category")
    fig.suptitle(f"{title}\n{privileged_line(summary['privileged'])}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


# ====================================================================== maps


def episode_map(rec: dict, house=None, px_per_m: float = 40.0) -> np.ndarray:
    """Top-down map of one finished episode (RGB uint8): path, options, chosen waypoints, keyframes."""
    import cv2

    from imaginenav_eval.sim.house_generator import house_for_scene
    from imaginenav_eval.sim.topdown import MapCanvas

    house = house or house_for_scene(rec["scene_id"])
    c = MapCanvas(house, px_per_m=px_per_m, labels=False)
    goal_ids = [rec["goal_object_id"]] if rec.get("goal_object_id") is not None else rec.get("goal_object_ids", [])
    for gid in goal_ids:
        x0, y0, x1, y1, _ = house.object(gid).bbox
        c._rect(c.img, (x0 - 0.08, y0 - 0.08, x1 + 0.08, y1 + 0.08), (255, 0, 160), 2)
    trace = rec.get("trace") or {}
    for k, cyc in enumerate(trace.get("cycles") or []):
        src = cyc.get("pose")
        for j, o in enumerate(cyc.get("options") or []):
            if src is not None:
                p0, p1 = c.to_px(src[0], src[1]), c.to_px(o[0], o[1])
                cv2.line(c.img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), OPTION_COLOR, 1, cv2.LINE_AA)
            c.marker(o[:2], color=OPTION_COLOR, radius_px=2)
        ch = cyc.get("choice")
        opts = cyc.get("options") or []
        if isinstance(ch, int) and 0 <= ch < len(opts):
            if src is not None:
                p0, p1 = c.to_px(src[0], src[1]), c.to_px(opts[ch][0], opts[ch][1])
                cv2.line(c.img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), CHOICE_COLOR, 2, cv2.LINE_AA)
            c.marker(opts[ch][:2], color=CHOICE_COLOR, radius_px=4)
            c.text(c.img, str(k + 1), (opts[ch][0] + 0.08, opts[ch][1] + 0.08), CHOICE_COLOR, scale=0.35)
    path = np.asarray(rec["path"], float)
    believed = trace.get("path") if rec.get("noise", "none") != "none" else None
    if believed and len(believed) > 1:  # under noise: where the agent's odometry put it (orange)
        c.path(np.asarray(believed, float)[:, :2], color=(255, 140, 0), thickness=1)
    c.path(path[:, :2], color=(0, 90, 255), thickness=2)
    for kf in trace.get("keyframes") or []:
        c.marker(kf["pose"][:2], color=TIER_COLORS.get(kf.get("tier"), (0, 0, 0)), radius_px=4, filled=False)
    c.marker(path[0, :2], color=(0, 170, 0), radius_px=5)
    c.agent(path[-1], color=(220, 0, 0))
    img = c.img
    head = np.full((34, img.shape[1], 3), 255, np.uint8)
    ok = "success" if rec["success"] else "failure"
    t1 = f"{rec['episode_id']} {rec['task']} {rec['category']}: {ok}, SPL {rec['spl']:.2f}, {rec['steps']} steps"
    cv2.putText(head, t1[:90], (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    head_text = "path blue" + (", believed orange" if believed else "") + ", options grey, chosen pink; keyframes: "
    legend = head_text + ", ".join(
        t for t in TIER_COLORS if any(k.get("tier") == t for k in trace.get("keyframes") or [])) if trace else ""
    cv2.putText(head, legend[:100], (4, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (60, 60, 60), 1, cv2.LINE_AA)
    return np.concatenate([head, img], axis=0)


def episode_maps(records: list[dict], folder, cols: int = 3) -> int:
    """One PNG per episode in ``folder`` and a grid of them as ``folder/../maps.png``."""
    import cv2

    from imaginenav_eval.sim.house_generator import house_for_scene

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    houses: dict = {}
    panels = []
    for rec in records:
        scene = rec["scene_id"]
        if scene not in houses:
            houses = {scene: house_for_scene(scene)}
        img = episode_map(rec, houses[scene])
        cv2.imwrite(str(folder / f"{rec['index']:05d}_{rec['episode_id']}.png"), img[:, :, ::-1])
        panels.append(img)
    if not panels:
        return 0
    size = (360, 320)
    tiles = []
    for p in panels:
        h, w = p.shape[:2]
        s = min(size[0] / w, size[1] / h)
        r = cv2.resize(p, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)
        t = np.full((size[1], size[0], 3), 255, np.uint8)
        t[:r.shape[0], :r.shape[1]] = r
        tiles.append(t)
    from imaginenav_eval.sim.topdown import panel_grid

    grid = panel_grid(tiles, cols=min(cols, len(tiles)))
    cv2.imwrite(str(folder.parent / "maps.png"), grid[:, :, ::-1])
    return len(panels)


def load_records(run) -> list[dict]:
    from imaginenav_eval.evaluation.run_folder import read_results

    return sorted(read_results(run).values(), key=lambda r: r["index"])


def read_json(path) -> dict:
    return json.loads(Path(path).read_text())
