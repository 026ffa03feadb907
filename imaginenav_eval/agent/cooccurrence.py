"""Commonsense co-occurrence prior: how strongly seeing one category suggests the target is near.

``PRIOR[target][seen]`` in [0, 1] is a hand-written guess at "if I see ``seen`` in a view, the
target is probably in that direction", the kind of commonsense a VLM brings (a sink suggests the
bathroom, so a toilet; a sofa suggests the living room, so a TV). The numbers follow ordinary
houses and agree with the simulator's furniture templates (``imaginenav_eval/sim/house_generator.py``:
toilets with sinks and bathtubs, beds with wardrobes, TVs on cabinets in front of sofas and
monitors on desks, chairs around tables and at desks, plants in many rooms' corners). They are not
fitted to the benchmark: the offline planner must not learn the test houses.

A user can replace the table with a JSON file ``{"target": {"seen": weight, ...}, ...}``
(:func:`load_prior`); missing pairs count as 0.
"""

from __future__ import annotations

import json
from pathlib import Path

from imaginenav_eval.sim.objects import CATEGORIES, DISTRACTOR_CATEGORIES, GOAL_CATEGORIES

PRIOR: dict[str, dict[str, float]] = {
    "chair": {"table": 0.9, "desk": 0.8, "tv_monitor": 0.35, "shelf": 0.35, "sofa": 0.3, "counter": 0.25,
              "cabinet": 0.2, "plant": 0.2, "bed": 0.15, "wardrobe": 0.1, "sink": 0.02, "bathtub": 0.0,
              "toilet": 0.0},
    "bed": {"wardrobe": 0.9, "cabinet": 0.4, "desk": 0.3, "tv_monitor": 0.2, "plant": 0.2, "chair": 0.15,
            "shelf": 0.1, "sofa": 0.05, "table": 0.05, "counter": 0.0, "sink": 0.05, "bathtub": 0.05,
            "toilet": 0.05},
    "plant": {"sofa": 0.55, "shelf": 0.5, "desk": 0.5, "table": 0.5, "tv_monitor": 0.45, "cabinet": 0.4,
              "chair": 0.4, "bed": 0.35, "counter": 0.3, "wardrobe": 0.3, "sink": 0.15, "bathtub": 0.15,
              "toilet": 0.15},
    "toilet": {"sink": 0.95, "bathtub": 0.9, "cabinet": 0.2, "wardrobe": 0.1, "bed": 0.1, "plant": 0.1,
               "shelf": 0.05, "counter": 0.05, "chair": 0.0, "table": 0.0, "desk": 0.0, "sofa": 0.0,
               "tv_monitor": 0.0},
    "tv_monitor": {"sofa": 0.9, "desk": 0.85, "cabinet": 0.6, "shelf": 0.4, "table": 0.4, "chair": 0.4,
                   "plant": 0.4, "bed": 0.3, "wardrobe": 0.2, "counter": 0.1, "sink": 0.0, "bathtub": 0.0,
                   "toilet": 0.0},
    "sofa": {"tv_monitor": 0.9, "table": 0.6, "shelf": 0.5, "plant": 0.5, "cabinet": 0.5, "chair": 0.3,
             "desk": 0.1, "counter": 0.1, "wardrobe": 0.05, "bed": 0.05, "sink": 0.0, "bathtub": 0.0,
             "toilet": 0.0},
}


def check_prior(prior: dict, where: str = "co-occurrence prior") -> dict[str, dict[str, float]]:
    """Validate a prior table: known category names, weights in [0, 1]; returns a clean copy."""
    known = set(CATEGORIES) - {"background"}
    out: dict[str, dict[str, float]] = {}
    if not isinstance(prior, dict):
        raise ValueError(f"{where}: expected an object {{target: {{seen: weight}}}}")
    for target, row in prior.items():
        if target not in GOAL_CATEGORIES:
            raise ValueError(f"{where}: unknown target category {target!r} (one of {', '.join(GOAL_CATEGORIES)})")
        if not isinstance(row, dict):
            raise ValueError(f"{where}: {target}: expected an object {{seen: weight}}")
        out[target] = {}
        for seen, w in row.items():
            if seen not in known:
                raise ValueError(f"{where}: {target}: unknown category {seen!r}")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0.0 <= float(w) <= 1.0:
                raise ValueError(f"{where}: {target}.{seen}: weight must be a number in [0, 1], got {w!r}")
            out[target][seen] = float(w)
    return out


def load_prior(path) -> dict[str, dict[str, float]]:
    """A prior table from a JSON file (same layout as :data:`PRIOR`)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    return check_prior(data, str(p))


def weight(target: str, seen: str, prior: dict | None = None) -> float:
    """How much seeing ``seen`` suggests ``target`` (0 for the target itself and unknown pairs)."""
    if seen == target:
        return 0.0
    return float((prior or PRIOR).get(target, {}).get(seen, 0.0))


__all__ = ["PRIOR", "check_prior", "load_prior", "weight", "GOAL_CATEGORIES", "DISTRACTOR_CATEGORIES"]
