"""Detector: is the goal in the current observation, and where (the paper's stopping rule).

Kinds (``make_detector(task, kind)``; ``auto`` = ``semantic`` for ObjectNav, ``sift`` for InsINav):

* ``semantic`` — the target category's pixels in the observation's semantic map, at least
  ``min_pixels`` of them with a measured depth (nearer than the far clip). Privileged
  (:data:`PRIV_SEMANTIC_DETECTOR`): ground-truth perception, as in Habitat's GT-semantics settings.
* ``sift`` — the goal instance found by OpenCV SIFT features between the goal image and the
  observation (both upscaled ``upscale`` = 2x first: 128-px images give too few keypoints;
  ``contrast`` = SIFT's contrastThreshold): Lowe's ratio test (``ratio``; a goal feature's nearest
  *other* goal feature competes too, so repeated textures such as tiles do not count), at least
  ``min_matches`` good matches, a RANSAC homography (``ransac_px`` reprojection threshold) with at
  least ``min_inliers`` inliers that is not degenerate (keeps orientation, scales area by at most
  ``max_scale`` either way). Only goal-image keypoints in its central ``center_fraction`` (0.5 of
  width and height) are used: goal images look at the instance (the task's convention), and the
  rest is mostly floor and walls that the same room shows from anywhere. No privileged
  information. On 30 grid-val InsINav episodes: 53/60 views near the goal-image pose detected
  (the misses: mostly chairs, thin and plainly textured; plants and beds match well),
  0/180 start-panorama views and 0/687 random views without the instance fired (41 of them
  showing another instance of the category). ``min_matches=8, min_inliers=6`` finds 57/60 but
  fired once in those 687 views (on another instance), so the defaults stay stricter.
* ``instance-oracle`` — the goal instance's pixels in the observation's instance map
  (``Goal.instance_id``). Privileged (:data:`PRIV_INSTANCE_DETECTOR`).
* ``learned`` — the goal category's pixels in the perception segmenter's prediction on the current
  RGB frame (:mod:`imaginenav_eval.agent.perception`; ``--perception CKPT``), one forward pass per
  step: at least ``min_pixels_128`` of them (at 128x128, scaled with the image area) with a measured
  depth, whose mean softmax probability is at least ``min_confidence`` (the rule: ``--perception-rule``,
  chosen on grid-train frames by ``imaginenav eval perception --tune``; default 50 px, 0.5). The mask
  then goes through the same localisation as ``semantic``'s; ``score`` is the mean probability.
  ``confirm`` (the rule's third value, default 1): a detection counts only when the ``confirm`` - 1
  steps before also detected the goal, each within 0.5 m of the next (odometry frame), so a sporadic
  false alarm does not start an approach or a STOP. No privileged information. On InsINav (a goal
  image, no category) it is ``matcher`` when a matcher checkpoint is given, else ``sift``, as ``auto`` is.
* ``matcher`` (InsINav) — the learned instance matcher (:mod:`imaginenav_eval.agent.matcher`): the
  segmenter's object proposals of the goal image's category, embedded by the matcher and compared with
  the goal crop's embedding; confirmed over consecutive steps. No privileged information.

Per-frame work is reused for frames seen before (:mod:`imaginenav_eval.agent.frame_cache`): ``sift``
keeps the SIFT features of the last 128 distinct frames, ``learned`` and ``matcher`` the segmenter's
labels (the perception's own cache), so an agent that loops through the same poses
pays once per frame; the detections are the ones a fresh computation gives.

The target's position: the detected pixels (target pixels, or the observation-side inlier
keypoints for ``sift``) with a depth nearer than the far clip are unprojected with the pinhole
model (z-depth, the observation's camera pitch) to the floor plane of the odometry frame; the
position is the median of those points (so the median depth), ``distance`` its range from the
agent. ``Detection.pixels`` is the pixel count (``sift``: the inlier count), ``score`` the share
of the image (``sift``: the inlier ratio).
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_eval.agent.frame_cache import FrameCache, frame_key
from imaginenav_eval.agent.types import (
    PRIV_GOAL_CATEGORY,
    PRIV_INSTANCE_DETECTOR,
    PRIV_SEMANTIC_DETECTOR,
    Detection,
    Goal,
    Intrinsics,
    Variant,
    choose_variant,
)


def unproject_to_odom(rows, cols, depth_values, agent_pose, intr: Intrinsics, pitch: float = 0.0) -> np.ndarray:
    """Pixels (row, col) with z-depths → (N, 2) floor-plane points (x, y) in the odometry frame."""
    z = np.asarray(depth_values, np.float64)
    xr = (np.asarray(cols, np.float64) + 0.5 - intr.cx) / intr.fx * z  # right
    yd = (np.asarray(rows, np.float64) + 0.5 - intr.cy) / intr.fy * z  # down
    # camera tilted up by pitch: forward = (cos p, up sin p), image-down = (sin p forward, -cos p up)
    fwd = z * math.cos(pitch) + yd * math.sin(pitch)
    x, y, yaw = (float(v) for v in agent_pose)
    fx_, fy_ = math.cos(yaw), math.sin(yaw)
    return np.stack([x + fwd * fx_ + xr * fy_, y + fwd * fy_ - xr * fx_], 1)


def confirmed(recent: list, det, confirm: int):
    """(the history to keep, ``det`` or None): ``det`` counts when the ``confirm`` - 1 steps before also detected
    the goal, each within ``CONFIRM_RADIUS`` of the next (a sporadic false alarm rarely repeats in the same
    place). ``recent`` is the caller's history of raw detections (None: none that step)."""
    if confirm <= 1:  # the default: nothing to remember
        return recent, det
    from imaginenav_eval.agent.perception import CONFIRM_RADIUS

    recent = (recent + [det])[-confirm:]
    if len(recent) < confirm or any(d is None for d in recent):
        return recent, None
    pts = [np.asarray(d.position, np.float64)[:2] for d in recent]
    if any(float(np.hypot(*(a - b))) > CONFIRM_RADIUS for a, b in zip(pts, pts[1:])):
        return recent, None
    return recent, det


class Detector:
    name = "detector"

    def __init__(self, min_pixels: int = 50):
        if min_pixels < 1:
            raise ValueError(f"min_pixels must be >= 1, got {min_pixels}")
        self.min_pixels = int(min_pixels)
        self.privileged: list[str] = []

    def detect(self, obs: dict, goal: Goal, agent_pose, intr: Intrinsics) -> Detection | None:
        raise NotImplementedError

    def _locate(self, rows, cols, obs, agent_pose, intr, count, score) -> Detection | None:
        depth = np.asarray(obs["depth"])
        rows = np.asarray(rows, np.int64)
        cols = np.asarray(cols, np.int64)
        z = depth[rows, cols]
        ok = np.isfinite(z) & (z > 0) & (z < intr.depth_range[1] - 1e-4)
        if not ok.any():
            return None
        pts = unproject_to_odom(rows[ok], cols[ok], z[ok], agent_pose, intr, float(obs.get("pitch", 0.0)))
        pos = np.median(pts, axis=0)
        dist = float(math.hypot(pos[0] - float(agent_pose[0]), pos[1] - float(agent_pose[1])))
        return Detection(pixels=int(count), position=pos, distance=dist, score=float(score))


class MaskDetector(Detector):
    """Target pixels from a ground-truth map (semantic category or instance id)."""

    def __init__(self, key: str, min_pixels: int = 50):
        super().__init__(min_pixels)
        self.key = key
        if key == "semantic":
            self.name = "semantic"
            self.privileged = [PRIV_SEMANTIC_DETECTOR]
        else:
            self.name = "instance-oracle"
            self.privileged = [PRIV_INSTANCE_DETECTOR]

    def privileged_for(self, task: str) -> list[str]:
        """The semantic detector on InsINav looks for the goal's category: its text is privileged there."""
        extra = [PRIV_GOAL_CATEGORY] if self.key == "semantic" and task == "insinav" else []
        return self.privileged + extra

    def detect(self, obs, goal, agent_pose, intr):
        if self.key == "semantic":
            if goal.category_index is None:
                raise ValueError("detector 'semantic' needs the goal category (InsINav: the goal-category privilege)")
            target = goal.category_index
        else:
            if goal.instance_id is None:
                raise ValueError("detector 'instance-oracle' needs Goal.instance_id (the InsINav goal instance)")
            target = goal.instance_id
        if self.key not in obs:
            raise ValueError(f"detector '{self.name}' needs the observation's '{self.key}' map")
        m = np.asarray(obs[self.key]) == target
        depth = np.asarray(obs["depth"])
        m &= np.isfinite(depth) & (depth < intr.depth_range[1] - 1e-4)  # measured, within range
        n = int(m.sum())
        if n < self.min_pixels:
            return None
        rows, cols = np.nonzero(m)
        return self._locate(rows, cols, obs, agent_pose, intr, n, n / m.size)


class SiftDetector(Detector):
    """The goal image's SIFT features matched in the observation (see the module docstring)."""

    name = "sift"

    def __init__(self, ratio: float = 0.75, min_matches: int = 10, min_inliers: int = 8,
                 ransac_px: float = 4.0, center_fraction: float = 0.5, max_scale: float = 16.0,
                 min_pixels: int = 1, upscale: int = 2, contrast: float = 0.02,
                 floor_clearance: float = 0.1):
        super().__init__(min_pixels)
        if not 0 < ratio < 1:
            raise ValueError(f"ratio must be in (0, 1), got {ratio}")
        if not 0 < center_fraction <= 1:
            raise ValueError(f"center_fraction must be in (0, 1], got {center_fraction}")
        self.ratio = float(ratio)
        self.min_matches = int(min_matches)
        self.min_inliers = max(4, int(min_inliers))
        self.ransac_px = float(ransac_px)
        self.center_fraction = float(center_fraction)
        self.max_scale = float(max_scale)
        self.upscale = max(1, int(upscale))
        self.contrast = float(contrast)
        self.floor_clearance = float(floor_clearance)
        self._goal_key = None
        self._goal = None
        self._sift = None
        self.frames = FrameCache()  # features of frames seen before (exact reuse: agent/frame_cache.py)
        self.last = {}  # diagnostics of the last call: matches, inliers

    def _features(self, rgb):
        import cv2

        if self._sift is None:
            self._sift = cv2.SIFT_create(contrastThreshold=self.contrast)
        gray = cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY)
        if self.upscale > 1:  # small (128 px) images: more and steadier keypoints at twice the size
            gray = cv2.resize(gray, None, fx=self.upscale, fy=self.upscale, interpolation=cv2.INTER_LINEAR)
        kp, des = self._sift.detectAndCompute(gray, None)
        pts = np.float32([k.pt for k in kp]).reshape(-1, 2) / self.upscale
        return pts, des

    def _goal_features(self, image):
        key = (id(image), image.shape, int(np.asarray(image).sum()))
        if key != self._goal_key:
            pts, des = self._features(image)
            h, w = image.shape[:2]
            f = (1 - self.center_fraction) / 2
            keep = ((pts[:, 0] >= f * w) & (pts[:, 0] <= (1 - f) * w)
                    & (pts[:, 1] >= f * h) & (pts[:, 1] <= (1 - f) * h))
            des = des[keep] if des is not None and keep.any() else None
            # distinctiveness: each goal feature's nearest other goal feature (tiles, grout and
            # wallpaper repeat inside the goal image; such features compete in the ratio test)
            own = np.full(len(pts[keep]), np.inf, np.float32)
            if des is not None and len(des) >= 2:
                import cv2

                for k, p in enumerate(cv2.BFMatcher(cv2.NORM_L2).knnMatch(des, des, k=2)):
                    if len(p) == 2:
                        own[k] = p[1].distance
            self._goal = (pts[keep], des, own)
            self._goal_key = key
        return self._goal

    def detect(self, obs, goal, agent_pose, intr):
        import cv2

        if goal.image is None:
            raise ValueError("detector 'sift' needs the goal image (InsINav)")
        gpts, gdes, own = self._goal_features(np.asarray(goal.image))
        self.last = {"matches": 0, "inliers": 0}
        if gdes is None or len(gdes) < 2:
            return None
        rgb = obs["rgb"]
        kp, des = self.frames.get(frame_key(rgb), lambda: self._features(rgb))
        if des is None or len(des) < 2:
            return None
        pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(gdes, des, k=2)
        # Lowe's ratio test, with the goal's own repeats as competitors too
        good = [p[0] for p in pairs if len(p) == 2
                and p[0].distance < self.ratio * min(p[1].distance, own[p[0].queryIdx])]
        self.last["matches"] = len(good)
        if len(good) < max(self.min_matches, 4):
            return None
        src = np.float32([gpts[m.queryIdx] for m in good]).reshape(-1, 1, 2)
        dst = np.float32([kp[m.trainIdx] for m in good]).reshape(-1, 1, 2)
        H, mask = cv2.findHomography(src, dst, cv2.RANSAC, self.ransac_px)
        if H is None or mask is None:
            return None
        inl = mask.ravel().astype(bool)
        n_in = int(inl.sum())
        self.last["inliers"] = n_in
        if n_in < self.min_inliers or n_in < self.min_pixels:
            return None
        det = np.linalg.det(H[:2, :2])
        if not (np.isfinite(det) and 1.0 / self.max_scale < det < self.max_scale):
            return None  # flipped or collapsed: not a view of the same plane-ish patch
        p = dst[inl, 0]
        h, w = np.asarray(obs["depth"]).shape
        cols = np.clip(p[:, 0].astype(np.int64), 0, w - 1)
        rows = np.clip(p[:, 1].astype(np.int64), 0, h - 1)
        return self._locate(rows, cols, obs, agent_pose, intr, n_in, n_in / len(good))


class LearnedDetector(Detector):
    """The goal category's mask predicted by the perception segmenter (see the module docstring)."""

    name = "learned"

    def __init__(self, perception, min_pixels_128: float = 50, min_confidence: float = 0.5, confirm: int = 1):
        super().__init__(max(1, int(round(min_pixels_128))))
        if int(confirm) != confirm or not 1 <= int(confirm) <= 20:
            raise ValueError(f"confirm must be a whole number of steps in 1..20, got {confirm}")
        if perception is None:
            raise ValueError("detector 'learned' needs a perception checkpoint (--perception)")
        if not (math.isfinite(min_pixels_128) and min_pixels_128 >= 1):
            raise ValueError(f"min_pixels_128 must be >= 1, got {min_pixels_128}")
        if not (math.isfinite(min_confidence) and 0.0 <= min_confidence <= 1.0):
            raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
        from imaginenav_eval.agent.perception import as_perception

        self.perception = as_perception(perception)
        self.min_pixels_128 = float(min_pixels_128)
        self.min_confidence = float(min_confidence)
        self.confirm = int(confirm)
        self._recent: list = []  # the last ``confirm`` steps' raw detections (None: none that step)
        self.last: dict = {}  # diagnostics of the last call: pixels, confidence, raw (before confirmation)

    def reset(self) -> None:
        """A new episode: forget the previous steps' detections (the confirmation's history)."""
        self._recent = []
        self.last = {}

    def _confirmed(self, det):
        """``det`` when the ``confirm`` - 1 steps before also detected the goal (:func:`confirmed`); else None."""
        self._recent, det = confirmed(self._recent, det, self.confirm)
        return det

    def detect(self, obs, goal, agent_pose, intr):
        return self._confirmed(self._raw(obs, goal, agent_pose, intr))

    def _raw(self, obs, goal, agent_pose, intr):
        from imaginenav_eval.agent.perception import scaled_pixels

        if not goal.category or goal.category not in self.perception.classes:
            raise ValueError(f"detector 'learned' needs an ObjectNav goal category the segmenter knows, got "
                             f"{goal.category!r}")
        target = self.perception.classes.index(goal.category)
        depth = np.asarray(obs["depth"])
        lab, conf = self.perception.segment(obs["rgb"], depth, use="step")
        m = (np.asarray(lab) == target) & np.isfinite(depth) & (depth > 0) & (depth < intr.depth_range[1] - 1e-4)
        n = int(m.sum())
        mean_conf = float(np.asarray(conf)[m].mean()) if n else 0.0
        self.last = {"pixels": n, "confidence": mean_conf}
        if n < scaled_pixels(self.min_pixels_128, *m.shape) or mean_conf < self.min_confidence:
            return None
        rows, cols = np.nonzero(m)
        return self._locate(rows, cols, obs, agent_pose, intr, n, mean_conf)


class MatcherDetector(Detector):
    """The goal instance found by the learned matcher among the segmenter's proposals
    (:mod:`imaginenav_eval.agent.matcher`)."""

    name = "matcher"

    def __init__(self, perception, matcher, min_pixels_128: float = 30, min_similarity: float = 0.75,
                 confirm: int = 2):
        from imaginenav_eval.agent.perception import as_perception

        if perception is None:
            raise ValueError("detector 'matcher' needs a perception checkpoint (--perception): it proposes the objects")
        if matcher is None:
            raise ValueError("detector 'matcher' needs a matcher checkpoint (--matcher)")
        if int(confirm) != confirm or not 1 <= int(confirm) <= 20:
            raise ValueError(f"confirm must be a whole number of steps in 1..20, got {confirm}")
        if not (math.isfinite(min_pixels_128) and min_pixels_128 >= 1):
            raise ValueError(f"min_pixels_128 must be >= 1, got {min_pixels_128}")
        if not (math.isfinite(min_similarity) and -1.0 <= min_similarity <= 1.0):
            raise ValueError(f"min_similarity must be in [-1, 1], got {min_similarity}")
        super().__init__(1)
        self.perception = as_perception(perception)
        self.matcher = matcher
        self.min_pixels_128 = float(min_pixels_128)
        self.min_similarity = float(min_similarity)
        self.confirm = int(confirm)
        self._goal_key = None
        self._goal = None  # (category, embedding) of the current goal image
        self._recent: list = []
        self.last: dict = {}

    def reset(self) -> None:
        self._recent = []
        self.last = {}

    def goal_for(self, image) -> tuple[str | None, np.ndarray | None]:
        """(category, unit embedding) of a goal image (cached for the episode's image)."""
        from imaginenav_data.instances import crop_instance
        from imaginenav_eval.agent.matcher import goal_category, image_key

        img = np.asarray(image)
        key = image_key(img)
        if key != self._goal_key:

            cat, mask = goal_category(self.perception, img)
            emb = None
            if cat is not None:
                c = crop_instance(img, mask, size=self.matcher.crop_size, margin=self.matcher.crop_margin)
                emb = self.matcher.embed(c[0], c[1])[0]
            self._goal, self._goal_key = (cat, emb), key
        return self._goal

    def _confirmed(self, det):
        self._recent, det = confirmed(self._recent, det, self.confirm)
        return det

    def detect(self, obs, goal, agent_pose, intr):
        return self._confirmed(self.raw(obs, goal, agent_pose, intr))

    def proposals(self, rgb, depth, category: str, goal_embedding, min_pixels: int, far: float):
        """(components, similarities): the segmenter's connected components of ``category`` with at least
        ``min_pixels`` pixels with a measured depth (nearer than ``far``), largest first, and each one's cosine
        similarity to ``goal_embedding`` (one matcher batch)."""
        from imaginenav_eval.agent.matcher import components

        depth = np.asarray(depth)
        lab, _ = self.perception.segment(rgb, depth, use="step", confidence=False)
        m = (np.asarray(lab) == self.perception.classes.index(category)) & np.isfinite(depth) & (depth > 0) & (
            depth < far - 1e-4)
        comps = components(m, min_pixels)
        if not comps:
            return [], np.zeros(0, np.float32)
        return comps, self._similarities([rgb] * len(comps), comps, goal_embedding)

    def _similarities(self, rgbs, masks, goal_embedding) -> np.ndarray:
        """Cosine similarity of each (rgb, component mask) crop to ``goal_embedding``: one matcher batch."""
        from imaginenav_data.instances import crop_instance

        crops = [crop_instance(r, c, size=self.matcher.crop_size, margin=self.matcher.crop_margin)
                 for r, c in zip(rgbs, masks)]
        z = self.matcher.embed(np.stack([c[0] for c in crops]), np.stack([c[1] for c in crops]))
        return z @ goal_embedding

    def instance_pixels(self, rgbs, category_masks, goal_image) -> list[tuple[int, float | None]]:
        """For each view: (pixels of its ``category_masks`` components the matcher takes for the goal instance,
        i.e. similarity >= the rule's, largest components of at least the rule's size; the best similarity, None
        without a component). All the views' components in one matcher batch; the goal image's category and
        embedding come from :meth:`goal_for` (cached). What the offline planner's instance target reads."""
        from imaginenav_eval.agent.matcher import components
        from imaginenav_eval.agent.perception import scaled_pixels

        cat, g = self.goal_for(goal_image)
        out: list[tuple[int, float | None]] = [(0, None)] * len(category_masks)
        if cat is None:
            return out
        owner, rgb_of, comps = [], [], []
        for i, (rgb, m) in enumerate(zip(rgbs, category_masks)):
            m = np.asarray(m, bool)
            for c in components(m, scaled_pixels(self.min_pixels_128, *m.shape)):
                owner.append(i)
                rgb_of.append(rgb)
                comps.append(c)
        if not comps:
            return out
        sims = self._similarities(rgb_of, comps, g)
        matched = [0] * len(category_masks)
        best: list[float | None] = [None] * len(category_masks)
        for i, c, s in zip(owner, comps, sims):
            best[i] = float(s) if best[i] is None else max(best[i], float(s))
            if s >= self.min_similarity:
                matched[i] += int(c.sum())
        return list(zip(matched, best))

    def raw(self, obs, goal, agent_pose, intr):
        """The best-matching proposal of this frame as a Detection (before confirmation), or None."""
        from imaginenav_eval.agent.perception import scaled_pixels

        if goal.image is None:
            raise ValueError("detector 'matcher' needs the goal image (InsINav)")
        if np.asarray(goal.image).shape != np.asarray(obs["rgb"]).shape:
            raise ValueError(f"detector 'matcher': the goal image is {np.asarray(goal.image).shape}, the camera's "
                             f"frames {np.asarray(obs['rgb']).shape}")
        cat, g = self.goal_for(goal.image)
        self.last = {"category": cat, "candidates": 0, "similarity": None}
        if cat is None:
            return None
        depth = np.asarray(obs["depth"])
        comps, sims = self.proposals(obs["rgb"], depth, cat, g, scaled_pixels(self.min_pixels_128, *depth.shape),
                                     intr.depth_range[1])
        self.last["candidates"] = len(comps)
        if not comps:
            return None
        k = int(np.argmax(sims))
        self.last["similarity"] = float(sims[k])
        if sims[k] < self.min_similarity:
            return None
        rows, cols = np.nonzero(comps[k])
        return self._locate(rows, cols, obs, agent_pose, intr, len(rows), float(sims[k]))


def _mask(key: str, tasks: tuple[str, ...]):
    def make(task: str, min_pixels: int = 50, **options) -> MaskDetector:
        name = "semantic" if key == "semantic" else "instance-oracle"
        if task not in tasks:
            raise ValueError(f"detector '{name}' needs an InsINav goal instance")
        if options:
            raise ValueError(f"detector '{name}' takes no options {sorted(options)}")
        return MaskDetector(key, min_pixels)

    return make


def _sift(task: str, min_pixels: int = 50, **options) -> SiftDetector:
    if task != "insinav":
        raise ValueError("detector 'sift' needs a goal image (InsINav)")
    return SiftDetector(**options)


def _learned(task: str, min_pixels: int = 50, perception=None, min_pixels_128: float = 50,
             min_confidence: float = 0.5, confirm: int = 1, matcher=None, match_rule=None, **options) -> Detector:
    if task == "insinav":  # the goal is an image, not a category: the matcher when there is one, else SIFT
        if matcher is not None:
            return _matcher(task, min_pixels, perception=perception, matcher=matcher, match_rule=match_rule)
        return SiftDetector(**options)
    if options:
        raise ValueError(f"detector 'learned' takes no options {sorted(options)}")
    return LearnedDetector(perception, min_pixels_128=min_pixels_128, min_confidence=min_confidence,
                           confirm=confirm)


def _matcher(task: str, min_pixels: int = 50, perception=None, matcher=None, match_rule=None, **options) -> Detector:
    if task != "insinav":
        raise ValueError("detector 'matcher' needs a goal image (InsINav), not an ObjectNav category")
    if options:
        raise ValueError(f"detector 'matcher' takes no options {sorted(options)}")
    from imaginenav_eval.agent.matcher import DEFAULT_MATCH_RULE

    return MatcherDetector(perception, matcher, **(match_rule or DEFAULT_MATCH_RULE))


def _auto(task: str, min_pixels: int = 50, **options) -> Detector:
    return DETECTORS["semantic" if task == "objectnav" else "sift"].factory(task, min_pixels, **options)


# the family's table (see :class:`imaginenav_eval.agent.types.Variant`); a detector is built per task
DETECTORS = {
    "auto": Variant(_auto, "semantic for ObjectNav, sift for InsINav", privileged=(PRIV_SEMANTIC_DETECTOR,)),
    "semantic": Variant(_mask("semantic", ("objectnav", "insinav")), "the goal category's pixels in the "
                        "ground-truth semantic map", privileged=(PRIV_SEMANTIC_DETECTOR,)),
    "sift": Variant(_sift, "the goal image matched by OpenCV SIFT + RANSAC (InsINav)"),
    "instance-oracle": Variant(_mask("instance", ("insinav",)), "the goal instance's pixels in the ground-truth "
                               "instance map (InsINav)", privileged=(PRIV_INSTANCE_DETECTOR,)),
    "learned": Variant(_learned, "the goal category's mask predicted by the perception segmenter (--perception; "
                       "on InsINav the matcher with --matcher, else sift)"),
    "matcher": Variant(_matcher, "the goal instance found by the learned matcher (--matcher) among the segmenter's "
                       "object proposals (--perception; InsINav)"),
}


def make_detector(task: str, kind: str = "auto", min_pixels: int = 50, perception=None, rule: dict | None = None,
                  matcher=None, match_rule: dict | None = None, **options) -> Detector:
    """``auto`` (``semantic`` for ObjectNav, ``sift`` for InsINav) | ``semantic`` | ``sift`` |
    ``instance-oracle`` | ``learned`` (:data:`DETECTORS`); ``options`` go to the SIFT detector (ratio,
    min_matches, min_inliers, ransac_px, center_fraction, max_scale). ``learned`` takes ``perception`` (a
    :class:`~imaginenav_eval.agent.perception.Perception` or segmenter runner) and ``rule``
    (``{"min_pixels_128", "min_confidence", "confirm"}``; default
    :data:`~imaginenav_eval.agent.perception.DEFAULT_RULE`)."""
    if task not in ("objectnav", "insinav"):
        raise ValueError(f"unknown task {task!r}; the detector serves objectnav and insinav")
    v = choose_variant(DETECTORS, kind, "--detector")
    if kind == "learned":
        from imaginenav_eval.agent.perception import DEFAULT_RULE

        options = {**options, "perception": perception, **(rule or DEFAULT_RULE)}
        if matcher is not None:
            options.update(matcher=matcher, match_rule=match_rule)
    elif kind == "matcher":
        options = {**options, "perception": perception, "matcher": matcher, "match_rule": match_rule}
    return v.factory(task, min_pixels, **options)
