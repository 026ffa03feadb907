"""Benchmark splits (``datasets/grid-*.json``): which house seeds, how many episodes of each task.

A split file records the house preset (``"preset"``: standard when absent, large for
``grid-val-large``), the generator version it was made with and, for evaluation splits, the
SHA-256 of the episodes it generates, so a change of the generator cannot go unnoticed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path

from imaginenav_data.errors import UserError


def _datasets_dir() -> Path:
    """The split files: the checkout's top-level datasets/ folder, shipped as the package data
    ``imaginenav_eval.datasets`` in a wheel; ``IMAGINENAV_DATASETS`` overrides both."""
    import os

    env = os.environ.get("IMAGINENAV_DATASETS")
    if env:
        return Path(env)
    pkg = Path(__file__).resolve().parents[1]  # imaginenav_eval/
    for cand in (pkg.parent / "datasets", pkg / "datasets"):  # checkout, then installed wheel
        if (cand / "grid-val.json").exists():
            return cand
    return pkg.parent / "datasets"


DATASETS_DIR = _datasets_dir()


@dataclasses.dataclass
class Split:
    name: str
    path: Path
    seeds: list[int]
    episodes_per_scene: dict[str, int]
    episode_seed: int
    generator_version: str
    checksums: dict[str, str]
    description: str = ""
    preset: str = "standard"  # the house preset of its houses (generate_house(seed, preset))

    def check_version(self) -> None:
        """UserError unless the split's generator version is what the simulator makes for its preset."""
        from imaginenav_eval.sim import generator_version

        want = generator_version(self.preset)
        if self.generator_version != want:
            raise UserError(f"{self.path}: field 'generator_version' is {self.generator_version!r} but the simulator "
                            f"is {want!r}")

    def require_standard(self, what: str) -> None:
        """UserError for commands that only take standard-preset houses (by seed)."""
        if self.preset != "standard":
            raise UserError(f"{self.path}: {what} takes standard houses only, and {self.name} holds {self.preset} "
                            "houses (use it with eval, sim episodes, collect-demos)")


def available_splits() -> list[str]:
    return sorted(p.stem for p in DATASETS_DIR.glob("grid-*.json"))


def load_split(name_or_path: str) -> Split:
    p = Path(name_or_path)
    if not p.suffix:
        p = DATASETS_DIR / f"{name_or_path}.json"
    if not p.exists():
        raise UserError(f"{p}: unknown split {name_or_path!r}; available: {', '.join(available_splits())}")
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{p}: not a readable split file ({exc})") from None
    for key in ("name", "scene_seeds", "episodes_per_scene", "episode_seed", "generator_version"):
        if key not in d:
            raise UserError(f"{p}: missing field '{key}'")
    ss = d["scene_seeds"]
    if isinstance(ss, dict):
        if (not all(isinstance(ss.get(k), int) for k in ("start", "stop"))
                or ss["stop"] <= ss["start"] or ss["start"] < 0):
            raise UserError(f"{p}: field 'scene_seeds' must be {{'start': a, 'stop': b}} with 0 <= a < b")
        seeds = list(range(ss["start"], ss["stop"]))
    elif isinstance(ss, list) and ss and all(isinstance(s, int) and s >= 0 for s in ss):
        seeds = list(ss)
    else:
        raise UserError(f"{p}: field 'scene_seeds' must be a range object or a list of non-negative integers")
    eps = d["episodes_per_scene"]
    if not isinstance(eps, dict) or not all(isinstance(v, int) and v >= 0 for v in eps.values()):
        raise UserError(f"{p}: field 'episodes_per_scene' must map task names to counts")
    from imaginenav_eval.sim import HOUSE_PRESETS

    preset = d.get("preset", "standard")
    if preset not in HOUSE_PRESETS:
        raise UserError(f"{p}: field 'preset' {preset!r} is not a house preset; choose {' or '.join(HOUSE_PRESETS)}")
    return Split(d["name"], p, seeds, dict(eps), int(d["episode_seed"]), d["generator_version"],
                 dict(d.get("checksums", {})), d.get("description", ""), preset)


def parse_seed_range(text: str) -> list[int]:
    """``"A..B"`` (inclusive: ``0..19`` is 20 houses), ``"A"``, or ``"A,B,C"``."""
    text = text.strip()
    m = re.fullmatch(r"(\d+)\.\.(\d+)", text)
    if m:
        a, b = int(m.group(1)), int(m.group(2))
        if b < a:
            raise UserError(f"--seeds {text!r}: the range ends before it starts")
        return list(range(a, b + 1))
    if re.fullmatch(r"\d+(,\d+)*", text):
        return [int(v) for v in text.split(",")]
    raise UserError(f"--seeds {text!r}: expected a range like 0..19, a seed, or a list like 3,5,8")


def episodes_checksum(episode_dicts: list[dict]) -> str:
    blob = json.dumps(episode_dicts, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()
