"""Figures quoted in the docs, computed from a pair dataset's own files so the text cannot drift.

``scripts/make_readme_figures.py`` writes :func:`pipeline_paragraphs` of ``out/where2imagine``
between the markers ``<!-- figures:NAME ... -->`` and ``<!-- /figures:NAME -->`` in README.md and
docs/data.md; ``tests/test_data_figures.py`` checks that those blocks equal what this module
makes of the pipeline output on disk (when there is one).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

ON_THE_SPOT_M = 0.05  # a pair whose target is nearer than this moved nowhere (the look-around)


def pipeline_figures(dataset_dir) -> dict:
    """Counts of a parquet pair dataset: its card's counts and timing, plus the on-the-spot pairs
    (target nearer than 5 cm) split by the sign of Δθ, read from the pair files."""
    from imaginenav_data.pair_datasets import read_pair_table

    d = Path(dataset_dir)
    card = json.loads((d / "card.json").read_text())
    c = card["counts"]
    if card.get("format") != "parquet":
        raise ValueError(f"{d}: pipeline figures need a parquet pair dataset")
    dist, dth = [], []
    for s in ("train", "val"):
        f = d / s / "pairs.parquet"
        if f.is_file():
            t = read_pair_table(f, columns=["dx", "dy", "dtheta"]).to_pydict()
            dist.append(np.hypot(t["dx"], t["dy"]))
            dth.append(np.degrees(t["dtheta"]))
    dist = np.concatenate(dist) if dist else np.zeros(0)
    dth = np.concatenate(dth) if dth else np.zeros(0)
    spot = dist < ON_THE_SPOT_M
    rule = card["config"]["pair_rule"]
    lo, hi = rule["depth_range"]
    return {
        "episodes": int(c["episodes_read"]),
        "frames": int(c["frames_read"]),
        "kept": int(c["kept_total"]),
        "dropped_horizon": int(c["dropped_horizon"]),
        "dropped_depth": int(c["dropped_depth"]),
        "dropped_dtheta": int(c["dropped_dtheta"]),
        "horizon": int(rule["horizon"]),
        "min_mean_depth": float(rule["min_mean_depth"]),
        "depth_metres": lo + float(rule["min_mean_depth"]) * (hi - lo),
        "max_dtheta_deg": float(rule["max_dtheta_deg"]),
        "on_the_spot": int(spot.sum()),
        "on_the_spot_minus": int((spot & (dth < 0)).sum()),
        "on_the_spot_plus": int((spot & (dth > 0)).sum()),
        "on_the_spot_dtheta_deg": sorted({int(round(v)) for v in dth[spot].tolist()}),
        "between_1mm_and_one_step": int(((dist >= 0.001) & (dist < 0.25)).sum()),
        "loop_seconds": float(card["timing"]["seconds"]),
        "loop_pairs_per_s": float(card["timing"]["pairs_per_s"]),
        "total_seconds": float(card["timing"]["total_seconds"]),
        "demonstrator": ((card.get("input") or {}).get("card") or {}).get("meta", {}).get("demonstrator"),
    }


def _n(v: int) -> str:
    return f"{v:,}"


_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten", "eleven", "twelve")


def _word(v: int) -> str:
    return _WORDS[v] if 0 <= v < len(_WORDS) else str(v)


def pipeline_paragraphs(f: dict) -> dict[str, str]:
    """The generated text blocks, by marker name."""
    pct = 100.0 * f["on_the_spot"] / max(f["kept"], 1)
    spot = (f"{_n(f['on_the_spot'])} of the kept pairs ({pct:.1f} %) are {_word(f['horizon'])} 30° turns on the spot "
            f"with no displacement: {_n(f['on_the_spot_minus'])} turned left ({f['horizon'] * 30}°, which wraps to "
            f"Δθ = −{360 - f['horizon'] * 30}°) and {_n(f['on_the_spot_plus'])} turned right (Δθ = "
            f"+{360 - f['horizon'] * 30}°)")
    readme = (
        f"The pipeline's dataset ({_n(f['episodes'])} human-like episodes, {_n(f['frames'])} frames) keeps "
        f"{_n(f['kept'])} pairs: {_n(f['dropped_horizon'])} frames have no t+{f['horizon']} inside their episode, "
        f"{_n(f['dropped_depth'])} look at something nearer than a mean normalised depth of "
        f"{f['min_mean_depth']:g} ({f['depth_metres']:.2f} m: our rooms are small), and {_n(f['dropped_dtheta'])} "
        f"turn more than {f['max_dtheta_deg']:g}° (mostly the look-around). {spot}; `--min-displacement 0.05` "
        f"drops them (off by default, as in the paper's rule)."
    )
    exact = ("; any threshold between 1 mm and 0.25 m (one step) drops exactly those"
             if f["between_1mm_and_one_step"] == 0 else "")
    data = (
        f"On the pipeline's {_n(f['episodes'])} human-like demonstrations (`out/demos`, {_n(f['frames'])} frames "
        f"→ {_n(f['kept'])} pairs) `--min-displacement 0.05` drops **{_n(f['on_the_spot'])} of {_n(f['kept'])} "
        f"pairs ({pct:.1f} %)**, every one a turn on the spot with zero displacement: "
        f"{_n(f['on_the_spot_minus'])} at Δθ = −30° and {_n(f['on_the_spot_plus'])} at +30°{exact}. "
        f"That build took {f['loop_seconds']:.2f} s in the build loop ({f['loop_pairs_per_s']:,.0f} pairs/s) and "
        f"{f['total_seconds']:.1f} s with listing, plots and card (`out/where2imagine/card.json`, `timing`)."
    )
    return {"pipeline-pairs": readme, "pipeline-look-around": data}


def marker_pattern(name: str) -> re.Pattern:
    return re.compile(r"(<!-- figures:" + re.escape(name) + r"\b[^>]*-->\n)(.*?)(\n<!-- /figures:"
                      + re.escape(name) + r" -->)", re.S)


def replace_blocks(text: str, blocks: dict[str, str]) -> tuple[str, list[str]]:
    """``text`` with each ``figures:NAME`` block's body replaced; returns (text, names found)."""
    found = []
    for name, body in blocks.items():
        pat = marker_pattern(name)
        if pat.search(text):
            found.append(name)
            text = pat.sub(lambda m: m.group(1) + body + m.group(3), text)
    return text, found


def read_blocks(text: str) -> dict[str, str]:
    out = {}
    for m in re.finditer(r"<!-- figures:([\w-]+)\b[^>]*-->\n(.*?)\n<!-- /figures:\1 -->", text, re.S):
        out[m.group(1)] = m.group(2)
    return out
