"""The learned InsINav instance matcher in the agent's loop (``--detector matcher``, issue #19).

Two learned models, no simulator labels:

The detector itself is :class:`imaginenav_eval.agent.detector.MatcherDetector`; this module holds its rule,
the goal's category from the goal image and the proposals (imported by the detector, never importing it).

* the **perception segmenter** (``--perception``, :mod:`imaginenav_eval.agent.perception`) proposes
  objects: on the goal image it gives the goal's category (:func:`goal_category`: the ObjectNav category
  with the most predicted pixels, those in the image's central half counted three times — goal images
  look at the instance) and the goal's mask (the connected component of that category nearest the
  centre); on every step it gives the category's connected components in the current frame;
* the **matcher** (``--matcher``, :mod:`imaginenav_train.matcher`) embeds each object crop (RGB + the
  component's mask, :func:`imaginenav_data.instances.crop_instance`, the crop it was trained on); a
  component whose cosine similarity to the goal crop's embedding is at least ``min_similarity`` is the
  goal, and the best one is localised as the ``semantic`` detector localises its mask.

The rule (``--matcher-rule``: ``MIN_PIXELS_128,MIN_SIMILARITY[,CONFIRM]``, chosen on grid-train frames
by ``imaginenav eval matcher --tune``): components need ``min_pixels_128`` pixels at 128x128 (scaled with
the image area) with a measured depth; ``confirm`` consecutive steps must each find the goal within
:data:`~imaginenav_eval.agent.perception.CONFIRM_RADIUS` of the last before a detection counts (the
anchors' several-consistent-frames rule: a single look-alike rarely repeats in the same place).

The agent also gives the inferred category to the planner (:meth:`ImagineNavAgent.reset`), so an
InsINav run needs no ``goal-category-text`` privilege: the category comes from the goal image.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.errors import UserError

DEFAULT_MATCH_RULE = {"min_pixels_128": 30, "min_similarity": 0.75, "confirm": 2}
CENTRE_WEIGHT = 3.0
MIN_GOAL_PIXELS_128 = 10


def parse_match_rule(text: str | None) -> dict:
    """``"MIN_PIXELS_128,MIN_SIMILARITY[,CONFIRM]"`` (None: :data:`DEFAULT_MATCH_RULE`) as a dict."""
    from imaginenav_eval.agent.perception import rule_values

    if text is None:
        return dict(DEFAULT_MATCH_RULE)
    px, sim, confirm = rule_values(text, "--matcher-rule", "MIN_SIMILARITY", "30,0.75,2", "matcher",
                                   DEFAULT_MATCH_RULE["confirm"])
    if not (math.isfinite(sim) and -1.0 <= sim <= 1.0):
        raise UserError(f"--matcher-rule {text!r}: MIN_SIMILARITY (cosine) must be in [-1, 1]")
    return {"min_pixels_128": px, "min_similarity": sim, "confirm": confirm}


def match_rule_option(value: str | None) -> str | None:
    """The CLI's ``--matcher-rule``: None, ``PIX,SIM[,CONFIRM]``, or the ``rule.json`` of ``eval matcher --tune``,
    as the ``PIX,SIM[,CONFIRM]`` string the spec keeps (its digest covers the values)."""
    from imaginenav_eval.agent.perception import rule_text

    value = rule_text(value, "--matcher-rule", "min_similarity", "MIN_SIMILARITY", "matcher", "a matcher rule file")
    if value is not None:
        parse_match_rule(value)
    return value


def components(mask: np.ndarray, min_pixels: int) -> list[np.ndarray]:
    """The 8-connected components of ``mask`` with at least ``min_pixels`` pixels, largest first."""
    import cv2

    m = np.ascontiguousarray(mask, np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_pixels]
    keep.sort(key=lambda i: -int(stats[i, cv2.CC_STAT_AREA]))
    return [lab == i for i in keep]


def _central(shape) -> np.ndarray:
    h, w = shape
    c = np.zeros((h, w), bool)
    c[h // 4:h - h // 4, w // 4:w - w // 4] = True
    return c


def image_key(img: np.ndarray) -> tuple:
    """What the goal-image caches compare: the whole image (a goal image is asked about every step)."""
    return img.shape, img.tobytes()


def goal_category(perception, image) -> tuple[str | None, np.ndarray | None]:
    """(category, goal mask) of an InsINav goal image from the segmenter (see the module docstring); (None, None)
    when no ObjectNav category has :data:`MIN_GOAL_PIXELS_128` pixels (scaled) in it. One segmenter pass per goal
    image: the result is kept on ``perception`` for the next caller."""
    img = np.asarray(image)
    key = image_key(img)
    cached = getattr(perception, "_goal_category_cache", None)
    if cached is not None and cached[0] == key:  # the agent and its detector ask once per episode each
        return cached[1]
    got = _goal_category(perception, img)
    perception._goal_category_cache = (key, got)
    return got


def _goal_category(perception, img) -> tuple[str | None, np.ndarray | None]:
    from imaginenav_eval.agent.perception import scaled_pixels
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES

    if perception.uses_depth:
        raise UserError("--perception: the InsINav goal image has no depth; the matcher needs an RGB segmenter "
                        "(train perception --inputs rgb)")
    lab, _ = perception.segment(img, None, use="step", confidence=False)
    lab = np.asarray(lab)
    centre = _central(lab.shape)
    need = scaled_pixels(MIN_GOAL_PIXELS_128, *lab.shape)
    best, best_score = None, 0.0
    for c in GOAL_CATEGORIES:
        m = lab == perception.classes.index(c)
        n = int(m.sum())
        score = n + (CENTRE_WEIGHT - 1.0) * int((m & centre).sum())
        if n >= need and score > best_score:
            best, best_score = c, score
    if best is None:
        return None, None
    comps = components(lab == perception.classes.index(best), 1)
    h, w = lab.shape
    yy, xx = np.mgrid[0:h, 0:w]

    def centre_dist(m):
        return float(np.hypot(yy[m] - (h - 1) / 2, xx[m] - (w - 1) / 2).min())

    comps = [m for m in comps if int(m.sum()) >= need] or comps
    return best, min(comps, key=lambda m: (centre_dist(m), -int(m.sum())))


def load_matcher(path, device: str = "cpu"):
    from imaginenav_train.matcher import MatcherRunner

    return MatcherRunner.from_checkpoint(path, device=device)


def load_spec_matcher(spec):
    """The instance matcher of ``spec.matcher`` (None without one)."""
    if not getattr(spec, "matcher", None):
        return None
    return load_matcher(spec.matcher)


def infer_goal(goal, perception):
    """An InsINav goal without its category (no goal-category privilege) with the category the segmenter sees
    in its goal image (:func:`goal_category`); other goals as they are. Returns (goal, the inferred category or
    None)."""
    import dataclasses

    if perception is None or goal.task != "insinav" or goal.category is not None or goal.image is None:
        return goal, None
    from imaginenav_eval.sim.objects import CATEGORY_INDEX

    cat, _ = goal_category(perception, goal.image)
    if cat is None:
        return goal, None
    return dataclasses.replace(goal, category=cat, category_index=CATEGORY_INDEX[cat],
                               category_source="goal-image"), cat
