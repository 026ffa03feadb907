"""Learned perception in the agent's loop: the segmenter instead of the simulator's label maps.

One :class:`Perception` per agent holds the loaded segmenter (``imaginenav train perception``,
checkpoint kind ``perception``, classes = :data:`imaginenav_eval.sim.objects.PERCEPTION_CLASSES`) and is
shared by its two users:

* the ``learned`` detector (:class:`LearnedDetector`, :mod:`imaginenav_eval.agent.detector`'s table):
  one forward pass per step on the current RGB frame (+ depth for an RGB-D model); the goal
  category's predicted pixels with a measured depth count when there are at least ``min_pixels``
  of them (the rule's ``min_pixels_128`` at 128x128, scaled with the image area, as the
  ``semantic`` detector's 50) and their mean softmax probability is at least ``min_confidence``.
  The mask then feeds the same localisation, approach and stop logic as the ``semantic`` detector's.
  On InsINav the goal is an image, not a category: ``learned`` falls back to ``sift`` there, as
  ``auto`` does (no privileged information either way);
* the offline planner's ``semantics="learned"``: the imagined views of a planning cycle go through
  the segmenter in ONE batch; their predicted label maps (in the planner's category indices: the
  structure classes floor / wall / ceiling count as background, pixels without depth - warp holes -
  as unknown, -1) replace the ground-truth ones, which are never read.

Neither reads simulator labels, so neither declares a privilege: with a non-privileged NVS and
controller the run's ``privileged`` list is empty, and the runner then strips every label map.

:meth:`Perception.stats` counts forward passes, images and CPU / wall seconds per use (``step``: the
detector, ``cycle``: the planner's batch) for the result lines and ``bench agent``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.frame_cache import FrameCache, frame_key

# the detector's rule without calibration: the semantic detector's pixel count and eval perception's confidence
DEFAULT_RULE = {"min_pixels_128": 50, "min_confidence": 0.5, "confirm": 1}
# a confirmed detection lies within this distance (metres, odometry frame) of the previous steps' ones
CONFIRM_RADIUS = 0.5
USES = ("step", "cycle")


def scaled_pixels(min_pixels_128: float, h: int, w: int) -> int:
    """A pixel count given at 128x128, scaled with the image area (at least 1)."""
    return max(1, int(round(float(min_pixels_128) * h * w / (128 * 128))))


def rule_values(text: str, option: str, second: str, example: str, tool: str,
                default_confirm: int) -> tuple[float, float, int]:
    """``"MIN_PIXELS_128,<second>[,CONFIRM]"`` as (pixels, second value, confirm), the pixels and confirm checked;
    a one-line error naming ``option`` otherwise. Shared by ``--perception-rule`` and ``--matcher-rule``."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        px, v2 = float(parts[0]), float(parts[1])
        confirm_f = float(parts[2]) if len(parts) == 3 else float(default_confirm)
    except (ValueError, IndexError):
        raise UserError(f"{option} {text!r}: expected MIN_PIXELS,{second}[,CONFIRM] (e.g. {example}) or a rule JSON "
                        f"file from `imaginenav eval {tool} --tune`") from None
    if not (math.isfinite(confirm_f) and confirm_f == int(confirm_f) and 1 <= confirm_f <= 20):
        raise UserError(f"{option} {text!r}: CONFIRM (consecutive steps) must be a whole number in 1..20")
    if not (math.isfinite(px) and px >= 1):
        raise UserError(f"{option} {text!r}: MIN_PIXELS (at 128x128) must be at least 1")
    return px, v2, int(confirm_f)


def rule_text(value: str | None, option: str, key: str, second: str, tool: str, what: str = "a rule file"):
    """A CLI rule option: None, ``PIX,V[,CONFIRM]``, or the ``rule.json`` that ``eval TOOL --tune`` writes (its
    ``min_pixels_128``, ``key`` and optional ``confirm``), as the ``PIX,V[,CONFIRM]`` string a spec keeps (its
    digest covers the values). Not parsed here: the caller parses the string."""
    if value is None:
        return None
    p = Path(value)
    if p.is_file():
        try:
            d = json.loads(p.read_text())
            value = f"{float(d['min_pixels_128']):.6g},{float(d[key]):.6g}"
            if d.get("confirm") is not None:
                value += f",{int(d['confirm'])}"
        except (ValueError, KeyError, TypeError):
            raise UserError(f"{option} {p}: not {what} (expected JSON with min_pixels_128 and {key}, from "
                            f"`imaginenav eval {tool} --tune`)") from None
    elif "," not in str(value):
        raise UserError(f"{option} {value}: no such file (give MIN_PIXELS,{second}[,CONFIRM] or a rule JSON file "
                        f"from `imaginenav eval {tool} --tune`)")
    return value


def parse_rule(text: str | None) -> dict:
    """``"MIN_PIXELS_128,MIN_CONFIDENCE[,CONFIRM]"`` (the spec's ``perception_rule``; None:
    :data:`DEFAULT_RULE`) as a dict. ``CONFIRM`` (default 1): how many consecutive steps must detect the
    goal, each within :data:`CONFIRM_RADIUS` of the last, before a detection counts."""
    if text is None:
        return dict(DEFAULT_RULE)
    px, conf, confirm = rule_values(text, "--perception-rule", "MIN_CONFIDENCE", "50,0.5 or 100,0.5,2", "perception",
                                    DEFAULT_RULE["confirm"])
    if not (math.isfinite(conf) and 0.0 <= conf <= 1.0):
        raise UserError(f"--perception-rule {text!r}: MIN_CONFIDENCE must be in [0, 1]")
    return {"min_pixels_128": px, "min_confidence": conf, "confirm": confirm}


def rule_option(value: str | None) -> str | None:
    """The CLI's ``--perception-rule``: None (the default rule), ``PIX,CONF[,CONFIRM]``, or the ``rule.json``
    that ``eval perception --tune`` writes (its optional ``confirm`` too), as the ``PIX,CONF[,CONFIRM]`` string
    the spec keeps (its digest covers the values)."""
    value = rule_text(value, "--perception-rule", "min_confidence", "MIN_CONFIDENCE", "perception")
    if value is not None:
        parse_rule(value)
    return value


def check_classes(classes, where) -> None:
    """A segmenter whose classes are not the simulator's perception classes: a one-line error naming ``where``."""
    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES

    if list(classes or []) != list(PERCEPTION_CLASSES):
        got = list(classes or [])
        raise UserError(f"{where}: the checkpoint's classes ({len(got)}: {', '.join(map(str, got[:4]))}, ...) differ "
                        f"from the simulator's perception classes ({len(PERCEPTION_CLASSES)})")


class Perception:
    """The agent's segmenter (a :class:`imaginenav_train.perception.SegmenterRunner`), with per-use counters."""

    def __init__(self, runner, source: str | None = None):
        check_classes(getattr(runner, "classes", None), source or "perception")
        from imaginenav_eval.sim.objects import CATEGORIES, PERCEPTION_CLASSES

        self.runner = runner
        self.source = source
        self.classes = list(PERCEPTION_CLASSES)
        # perception class -> the planner's category index (structure classes: background)
        self.to_category = np.array([i if i < len(CATEGORIES) else 0 for i in range(len(PERCEPTION_CLASSES))],
                                    np.int32)
        self.uses_depth = bool(getattr(runner, "uses_depth", False))
        import inspect

        try:  # a runner with predict(..., confidence=False) can skip the softmax when only labels are needed
            self._labels_only = "confidence" in inspect.signature(runner.predict).parameters
        except (TypeError, ValueError):
            self._labels_only = False
        self._n = {f"{u}_{k}": 0 for u in USES for k in ("calls", "images", "cached")}
        self.frames = FrameCache()  # labels of single frames seen before (exact reuse)
        self._s = {f"{u}_{k}": 0.0 for u in USES for k in ("cpu_s", "wall_s")}
        self._snap: dict = {}
        self.last_batch = 0

    @classmethod
    def from_checkpoint(cls, path, device: str = "cpu") -> "Perception":
        from imaginenav_train.perception import SegmenterRunner

        return cls(SegmenterRunner.from_checkpoint(path, device=device), source=str(path))

    def segment(self, rgb, depth=None, use: str = "step", confidence: bool = True):
        """(labels, confidence) for one frame (H, W, 3) or a batch (B, H, W, 3): ONE forward pass. Labels are
        perception-class indices (int64), confidence the argmax's softmax probability (None with
        ``confidence=False``: cheaper, for callers that only need the labels)."""
        if use not in USES:
            raise ValueError(f"use: expected one of {USES}, got {use!r}")
        rgb = np.asarray(rgb)
        if self.uses_depth and depth is None:
            raise ValueError("this perception checkpoint takes depth as well as RGB (inputs rgbd)")
        t0, p0 = time.perf_counter(), time.process_time()
        d = depth if self.uses_depth else None
        want_conf = bool(confidence or not self._labels_only)

        def run():
            return self.runner.predict(rgb, d) if want_conf else self.runner.predict(rgb, d, confidence=False)

        def run_kept():
            out = run()
            for a in out:  # kept in the frame cache and handed out again: nobody may change them
                if isinstance(a, np.ndarray):
                    a.flags.writeable = False
            return out

        if rgb.ndim == 3:  # one frame (a step): a frame seen before gets its labels again (agent/frame_cache.py)
            hits = self.frames.hits
            lab, conf = self.frames.get(frame_key(rgb, d, extra=(want_conf,)), run_kept)
            self._n[f"{use}_cached"] += self.frames.hits - hits
        else:
            lab, conf = run()
        self._s[f"{use}_wall_s"] += time.perf_counter() - t0
        self._s[f"{use}_cpu_s"] += time.process_time() - p0
        self._n[f"{use}_calls"] += 1
        self._n[f"{use}_images"] += 1 if rgb.ndim == 3 else int(rgb.shape[0])
        self.last_batch = 1 if rgb.ndim == 3 else int(rgb.shape[0])
        return lab, conf

    def category_maps(self, rgbs, depths=None) -> np.ndarray:
        """The imagined views' semantic maps in the planner's category indices, from ONE forward pass over the
        batch ``rgbs`` (N, H, W, 3): structure classes are background, pixels whose depth is known to be
        missing (``depth <= 0``: warp holes) are unknown (-1)."""
        rgbs = np.asarray(rgbs)
        d = None if depths is None else np.asarray(depths, np.float32)
        lab, _ = self.segment(rgbs, d, use="cycle", confidence=False)
        sem = self.to_category[np.asarray(lab, np.int64)]
        if d is not None:
            sem = np.where(np.isfinite(d) & (d > 0), sem, -1).astype(np.int32)
        return sem

    def reset_episode(self) -> None:
        self._snap = {**self._n, **self._s}

    def stats(self) -> dict:
        """This episode's counters (since :meth:`reset_episode`): calls, images, CPU and wall seconds per use."""
        cur = {**self._n, **self._s}
        return {k: (round(v - self._snap.get(k, 0), 6) if isinstance(v, float) else v - self._snap.get(k, 0))
                for k, v in cur.items()}


def as_perception(obj, source: str | None = None) -> Perception:
    """A :class:`Perception` from one, or from a bare segmenter runner (tests pass fresh models)."""
    return obj if isinstance(obj, Perception) else Perception(obj, source=source)


def load_perception(spec) -> Perception:
    """The perception of ``spec.perception`` (a one-line error without one)."""
    if not getattr(spec, "perception", None):
        raise UserError("--perception: --detector learned and --planner-semantics learned need a perception "
                        "checkpoint (imaginenav train perception)")
    return Perception.from_checkpoint(spec.perception)


def needs_perception(spec) -> bool:
    """Whether the agent of ``spec`` runs the segmenter (the learned detector or the planner's learned semantics)."""
    return spec.detector in ("learned", "matcher") or (spec.agent == "imaginenav" and spec.planner == "offline"
                                                       and getattr(spec, "planner_semantics", "truth") == "learned")
