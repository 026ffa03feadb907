"""``offline``: scores each imagined view from its semantic map (ground truth: privileged; or the perception
segmenter's prediction on the imagined RGB: ``semantics="learned"``), a co-occurrence prior, open space,
novelty and how unexplored its waypoint is; no network."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from imaginenav_eval.agent.planners.base import MAX_MEMORY, Planner, _unit, memory_subset
from imaginenav_eval.agent.types import PRIV_GOAL_CATEGORY, PRIV_OFFLINE_PLANNER, Decision, Goal

INPUT_SETS = ("full", "vlm")  # the offline planner's inputs: all it can use, or only what the VLM planner is shown
SEMANTICS = ("truth", "learned")  # where the imagined views' semantic maps come from
TARGETS = ("category", "instance")  # what the target term counts: the goal's category, or the matched goal instance
# goal-category objects the agent already went to look at stop luring it: on InsINav only (auto), always, never
CHECKED = ("auto", "on", "off")
GOAL_IMAGE_MATCHED = "goal-image(matched in imagined-rgb)"


def _known(sem: np.ndarray) -> np.ndarray:
    """The pixels of a semantic map with a category (holes of a warped view, -1, are unknown, not background)."""
    from imaginenav_eval.sim.objects import CATEGORIES

    return (sem >= 0) & (sem < len(CATEGORIES))

class OfflinePlanner(Planner):
    """Scores each imagined view; privileged: it reads the views' ground-truth semantic maps.

    score = w_target · target + w_cooc · cooc + w_open · open + w_novel · novelty, where

    * ``target`` = 0 unless the goal category covers at least ``min_target_share`` of the view's
      known pixels, then 1 + min(1, share / 0.05) (1..2): with the default weight 10 a view showing
      the target beats any view that does not; a bigger share wins among those that do;
    * ``cooc`` = noisy-or over the other categories seen at least ``cooc_min_depth`` (2.5 m) away:
      1 − Π(1 − prior(target, c) · p_c), with p_c = min(1, share_c / 0.02) for categories covering at
      least ``min_share`` of the view that far. Nearer objects are in the room the view already shows
      (had the target been there it would be visible); a related object farther away hints at a
      region not explored yet. (On ObjectNav episode starts, one decision over the current views,
      this beat counting every pixel: docs/planner.md has the figures.) Without depth, every pixel counts;
    * ``open`` = mean of the imagined depth normalised to the sensor range over the central third of
      the columns (known pixels only; holes and missing depth give 0.5, no preference);
    * ``novelty`` = 1 − max cosine similarity between the view's embedding and the memory keyframes'
      (only with an ``embed`` callable and keyframes; else 0 for every option);
    * ``unexplored`` = min(1, d / ``unexplored_radius``), d = the distance from the option's waypoint to
      the nearest memory keyframe's pose (odometry: what the agent itself recorded, not privileged); 0 for
      every option without keyframes. A mapless agent that compares views one by one otherwise keeps
      choosing waypoints it has already stood at (the quickstart's maps: it circled in the start room);
      the memory is what tells it where it has been, as in the paper's memory ablation.

    Ties (within 1e-9) are broken by a draw seeded with (seed, step). The reason string names the
    term with the largest lead over the runner-up ("decided by ...").

    ``inputs``: ``full`` (the default, all of the above) or ``vlm``: only what the VLM planner is shown,
    for a like-for-like row beside it: no depth (``open`` is 0 for every option and ``cooc`` counts every
    pixel), no ``unexplored`` (no poses), and ``novelty`` against the ``max_memory`` keyframes the VLM
    planner would be shown (:func:`memory_subset`), not against every keyframe. The semantic maps stay
    (they stand for what the VLM reads off the imagined RGB; privileged unless learned).

    ``semantics``: ``truth`` (the default: the views' ground-truth or warped ground-truth maps,
    privileged: :data:`PRIV_OFFLINE_PLANNER`) or ``learned``: the maps are the perception segmenter's
    prediction on the imagined RGB views (``segmenter``: a
    :class:`~imaginenav_eval.agent.perception.Perception`), all the cycle's views in ONE forward pass;
    structure classes count as background, pixels without depth (warp holes) as unknown. Any
    ground-truth map an option carries is ignored. Not privileged.

    ``target``: ``category`` (the default: every goal-category pixel counts for ``target``) or ``instance``
    (InsINav with learned semantics and the matcher detector, which the agent hands over each episode as
    :attr:`instance`): only the goal-category components the matcher takes for the goal instance (its rule's
    size and similarity, the goal image's embedding) count in full; a view whose goal-category pixels it does
    not take for the goal scores ``unmatched_target`` (0.3) times the category term, so a look-alike is a
    weaker lure than the goal itself and still better than nothing (the matcher sees imagined, holed views).
    Without a matcher or a goal image it is ``category``. Not privileged: the goal image is the task's input.

    ``checked``: goal-category objects the agent has already gone to look at stop counting for ``target``.
    When a cycle's chosen view shows goal-category pixels (its target term > 0), the centre of those pixels
    (unprojected with the imagined depth from the option's waypoint, in the odometry frame) is recorded if the
    waypoint lies within ``check_distance`` (4 m) of it: the agent then walks to that waypoint facing the
    object with its detector on every step, so had it been the goal the episode would have switched to the
    approach. From the next cycle on, goal-category pixels of an imagined view that unproject within
    ``checked_radius`` (1 m) of a recorded centre count as background. ``auto`` (the default) is on for
    InsINav and off for ObjectNav: an InsINav episode has one goal instance, so a same-category object the
    detector passed over is a look-alike, and without this the planner kept choosing it (on 100 grid-train
    episodes with the instance oracle, 48 of 52 failures ran to the step limit around look-alikes, 41 % of
    their cycles decided by a look-alike in view, and the goal's room visited in 1 of the 48); on ObjectNav
    every instance is a goal, so an object the detector passed over is a miss the planner should not give up
    on. Needs the imagined depth and the waypoints, so it is off with ``inputs="vlm"``. Not privileged: the
    imagined views, their depth and the agent's own choices.
    """

    name = "offline"
    TERMS = ("target", "cooccurrence", "open_space", "novelty", "unexplored")
    # the novelty term embeds every option's view (the agent batches them with the memory's frames)
    embeds_options = True

    def __init__(self, seed: int = 0, w_target: float = 10.0, w_cooc: float = 0.5, w_open: float = 1.0,
                 w_novel: float = 0.75, min_target_share: float = 0.001, min_share: float = 0.002,
                 cooc_min_depth: float = 2.5, cooccurrence=None, depth_range: tuple[float, float] = (0.5, 5.0),
                 w_unexplored: float = 1.5, unexplored_radius: float = 2.0, inputs: str = "full",
                 max_memory: int = MAX_MEMORY, semantics: str = "truth", segmenter=None, target: str = "category",
                 unmatched_target: float = 0.3, checked: str = "auto", checked_radius: float = 1.0,
                 check_distance: float = 4.0):
        super().__init__(seed)
        if checked not in CHECKED:
            raise ValueError(f"checked: expected auto, on or off, got {checked!r}")
        self.checked = checked
        self._checked: list[np.ndarray] = []  # this episode's checked goal-category centres (odometry x, y)
        self._pending: np.ndarray | None = None  # the last chosen view's, recorded when the next cycle starts
        self.intrinsics = None  # the agent's camera (attach_camera); else the views' size at the default field of view
        if target not in TARGETS:
            raise ValueError(f"target: expected category or instance, got {target!r}")
        if target == "instance" and semantics != "learned":
            raise ValueError("target instance needs semantics learned (the matcher reads the segmenter's components)")
        self.target = target
        self.instance = None  # the episode's MatcherDetector (target instance: attach_detector)
        if semantics not in SEMANTICS:
            raise ValueError(f"semantics: expected truth or learned, got {semantics!r}")
        if semantics == "learned" and segmenter is None:
            raise ValueError("semantics learned needs the perception segmenter (--perception)")
        self.semantics = semantics
        self.segmenter = None
        if semantics == "learned":
            from imaginenav_eval.agent.perception import as_perception

            self.segmenter = as_perception(segmenter)
        if inputs not in INPUT_SETS:
            raise ValueError(f"inputs: expected full or vlm, got {inputs!r}")
        if isinstance(max_memory, bool) or not isinstance(max_memory, int) or max_memory < 0:
            raise ValueError(f"max_memory: expected an integer >= 0, got {max_memory!r}")
        self.input_set = inputs
        self.max_memory = max_memory
        from imaginenav_eval.agent import cooccurrence as co

        for k, v in (("w_target", w_target), ("w_cooc", w_cooc), ("w_open", w_open), ("w_novel", w_novel),
                     ("min_target_share", min_target_share), ("min_share", min_share),
                     ("cooc_min_depth", cooc_min_depth), ("w_unexplored", w_unexplored),
                     ("unexplored_radius", unexplored_radius), ("unmatched_target", unmatched_target),
                     ("checked_radius", checked_radius), ("check_distance", check_distance)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{k}: expected a number >= 0, got {v!r}")
        self.w = {"target": float(w_target), "cooccurrence": float(w_cooc), "open_space": float(w_open),
                  "novelty": float(w_novel), "unexplored": float(w_unexplored)}
        if unexplored_radius <= 0:
            raise ValueError(f"unexplored_radius: expected a number > 0, got {unexplored_radius!r}")
        self.unexplored_radius = float(unexplored_radius)
        self.unmatched_target = float(unmatched_target)
        self.checked_radius = float(checked_radius)
        self.check_distance = float(check_distance)
        self.min_target_share = float(min_target_share)
        self.min_share = float(min_share)
        self.cooc_min_depth = float(cooc_min_depth)
        if cooccurrence is None:
            self.prior = co.PRIOR
        elif isinstance(cooccurrence, dict):
            self.prior = co.check_prior(cooccurrence)
        else:
            self.prior = co.load_prior(cooccurrence)
        lo, hi = (float(x) for x in depth_range)
        if not 0 <= lo < hi:
            raise ValueError(f"depth_range: expected 0 <= near < far, got {depth_range!r}")
        self.depth_range = (lo, hi)
        self.privileged = [] if semantics == "learned" else [PRIV_OFFLINE_PLANNER]

    def privileged_for(self, task: str) -> list[str]:
        """On InsINav the semantic terms need the goal instance's category: with ground-truth semantics it is the
        category as text (the task gives only the goal image), one more privilege there; with learned semantics
        it is what the agent's segmenter sees in the goal image (none seen: no target term), no privilege."""
        return self.privileged + ([PRIV_GOAL_CATEGORY] if task == "insinav" and self.privileged else [])

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._checked, self._pending = [], None

    def attach_camera(self, intrinsics) -> None:
        """The agent's camera (the agent calls this at reset): the ``checked`` rule unprojects with it."""
        self.intrinsics = intrinsics
        self._checked, self._pending = [], None

    def checks(self, goal: Goal) -> bool:
        """Whether the ``checked`` rule is on for this goal's task (and the planner sees depth and waypoints)."""
        if self.input_set == "vlm" or self.checked == "off":
            return False
        return self.checked == "on" or goal.task == "insinav"

    def _target_points(self, o, goal: Goal):
        """(rows, cols of the option's goal-category pixels with a measured depth, their (N, 2) odometry points)
        or None when the option has no semantic map or depth."""
        if o.semantic is None or o.depth is None or goal.category_index is None:
            return None
        from imaginenav_eval.agent.detector import unproject_to_odom
        from imaginenav_eval.agent.types import Intrinsics

        sem = np.asarray(o.semantic)
        dep = np.asarray(o.depth, np.float64)
        if dep.shape != sem.shape:
            return None
        m = (sem == goal.category_index) & np.isfinite(dep) & (dep > 0)
        rows, cols = np.nonzero(m)
        cam = self.intrinsics
        if cam is None or (cam.height, cam.width) != sem.shape:
            kw = {} if cam is None else {"hfov_deg": cam.hfov_deg}
            cam = Intrinsics(width=sem.shape[1], height=sem.shape[0], **kw)
        return rows, cols, unproject_to_odom(rows, cols, dep[rows, cols], np.asarray(o.pose, np.float64), cam)

    def _skip_checked(self, options, goal: Goal) -> tuple[list, list]:
        """(the options with goal-category pixels near a checked centre set to background, per option: the
        centre of its remaining goal-category pixels or None, and how many pixels were skipped)."""
        out, meta = [], []
        C = np.stack(self._checked) if self._checked else None
        for o in options:
            tp = self._target_points(o, goal)
            if tp is None or not len(tp[0]):
                out.append(o)
                meta.append((None, 0))
                continue
            rows, cols, pts = tp
            drop = np.zeros(len(pts), bool)
            if C is not None:
                drop = np.sqrt(((pts[:, None, :] - C[None]) ** 2).sum(-1)).min(axis=1) <= self.checked_radius
            if drop.any():
                sem = np.array(o.semantic, copy=True)
                sem[rows[drop], cols[drop]] = 0
                o = dataclasses.replace(o, semantic=sem)
            out.append(o)
            meta.append((pts[~drop].mean(axis=0) if (~drop).any() else None, int(drop.sum())))
        return out, meta

    def attach_detector(self, detector) -> None:
        """The episode's detector (the agent calls this at reset): the instance target reads a matcher's
        :meth:`~imaginenav_eval.agent.detector.MatcherDetector.instance_pixels`; any other, the category."""
        ok = self.target == "instance" and callable(getattr(detector, "instance_pixels", None))
        self.instance = detector if ok else None

    def _target_term(self, share: float) -> float:
        """1 + min(1, share / 0.05) for a share of at least ``min_target_share``; else 0."""
        return (1.0 + min(1.0, share / 0.05)) if share >= self.min_target_share and share > 0 else 0.0

    # -- terms
    def _semantic_terms(self, sem, depth, goal: Goal) -> tuple[float, float, float, list]:
        """(target term, target share, cooc term, [(category, far share, weight), ...])."""
        from imaginenav_eval.sim.objects import CATEGORIES

        if sem is None:
            return 0.0, 0.0, 0.0, []
        s = np.asarray(sem).reshape(-1)
        known = _known(s)
        if not known.any():
            return 0.0, 0.0, 0.0, []
        n_known = int(known.sum())
        share = np.bincount(s[known].astype(np.int64), minlength=len(CATEGORIES)) / n_known
        d = None if depth is None else np.asarray(depth, np.float64).reshape(-1)
        if d is not None and d.shape == s.shape and self.cooc_min_depth > 0:
            far = known & np.isfinite(d) & (d >= self.cooc_min_depth)
            far_share = np.bincount(s[far].astype(np.int64), minlength=len(CATEGORIES)) / n_known
        else:
            far_share = share
        ci_goal = goal.category_index if goal.category_index is not None else -1
        t_share = float(share[ci_goal]) if 0 < ci_goal < len(share) else 0.0
        target = self._target_term(t_share)
        keep = 1.0
        seen = []
        for ci in np.nonzero(far_share >= max(self.min_share, 1e-12))[0]:
            name = CATEGORIES[int(ci)]
            if ci == 0 or name == goal.category or goal.category is None:
                continue
            from imaginenav_eval.agent.cooccurrence import weight

            w = weight(goal.category, name, self.prior)
            if w <= 0:
                continue
            p = min(1.0, float(far_share[ci]) / 0.02)
            keep *= 1.0 - w * p
            seen.append((name, float(far_share[ci]), w))
        seen.sort(key=lambda x: -x[1] * x[2])
        return target, t_share, 1.0 - keep, seen

    def _instance_shares(self, options, goal: Goal) -> list[tuple[float, float | None]] | None:
        """Per option (share of its known pixels the matcher takes for the goal instance, best similarity), or
        None when the target is the category (no instance matcher this episode, no goal image or category)."""
        if self.target != "instance" or self.instance is None or goal.image is None or goal.category_index is None:
            return None
        if any(o.rgb is None or o.semantic is None for o in options):
            return None
        sems = [np.asarray(o.semantic) for o in options]
        counts = self.instance.instance_pixels([np.asarray(o.rgb) for o in options],
                                               [m == goal.category_index for m in sems], goal.image)
        known = [max(1, int(_known(m).sum())) for m in sems]
        return [(n / k, best) for (n, best), k in zip(counts, known)]

    def _open(self, depth) -> float | None:
        if depth is None:
            return None
        d = np.asarray(depth, np.float64)
        if d.ndim != 2:
            return None
        w = d.shape[1]
        c = d[:, w // 3: w - w // 3]
        ok = np.isfinite(c) & (c > 0)
        if not ok.any():
            return None
        lo, hi = self.depth_range
        return float(np.clip((c[ok] - lo) / (hi - lo), 0.0, 1.0).mean())

    def _novelty(self, options, keyframes, embed) -> np.ndarray | None:
        if embed is None or not keyframes:
            return None
        kf = []
        need = []
        for k in keyframes:
            if k.embedding is not None:
                kf.append(np.asarray(k.embedding, np.float64).reshape(-1))
            elif k.rgb is not None:
                need.append(k.rgb)
        if need:
            kf.extend(np.asarray(embed(np.stack(need)), np.float64).reshape(len(need), -1))
        if not kf:
            return None
        rgbs = [o.rgb for o in options]
        if any(r is None for r in rgbs):
            return None
        e = np.asarray(embed(np.stack(rgbs)), np.float64).reshape(len(options), -1)
        K = np.stack(kf)
        if K.shape[1] != e.shape[1]:
            raise ValueError(f"novelty: keyframe embeddings have {K.shape[1]} dims, embed() gives {e.shape[1]}")
        sim = _unit(e) @ _unit(K).T
        return np.clip(1.0 - sim.max(axis=1), 0.0, 1.0)

    def _unexplored(self, options, keyframes) -> np.ndarray | None:
        poses = [np.asarray(k.pose, np.float64).reshape(-1)[:2] for k in keyframes if k.pose is not None]
        if not poses:
            return None
        P = np.stack(poses)
        W = np.stack([np.asarray(o.pose, np.float64).reshape(-1)[:2] for o in options])
        d = np.sqrt(((W[:, None, :] - P[None, :, :]) ** 2).sum(-1)).min(axis=1)
        return np.clip(d / self.unexplored_radius, 0.0, 1.0)

    def inputs(self) -> list[str]:
        w, vlm = self.w, self.input_set == "vlm"
        out = []
        if w["novelty"] > 0 or self.semantics == "learned":
            out.append("imagined-rgb")  # embedded for novelty; segmented for learned semantics
        out.append("imagined-semantic(learned from imagined-rgb)" if self.semantics == "learned"
                   else "imagined-semantic")
        if not vlm and (w["open_space"] > 0 or (w["cooccurrence"] > 0 and self.cooc_min_depth > 0)):
            out.append("imagined-depth")
        if not vlm and w["unexplored"] > 0:
            out += ["option-waypoints", "keyframe-poses"]
        if w["novelty"] > 0:
            out.append(f"keyframe-rgb(<={self.max_memory})" if vlm else "keyframe-embeddings(all)")
        from imaginenav_eval.agent.planners.base import GOAL_CATEGORY_FROM_IMAGE

        if self.target == "instance" and self.instance is not None:
            out.append(GOAL_IMAGE_MATCHED)
        if not vlm and self.checked != "off":
            out.append("checked-targets(own choices" + (", insinav)" if self.checked == "auto" else ")"))
        return (out + (["goal-category-text"] if self._goal_text else [])
                + ([GOAL_CATEGORY_FROM_IMAGE] if self._goal_from_image else []))

    def learned_maps(self, options) -> list:
        """The options with their semantic maps replaced by the segmenter's (one batch for all of them)."""
        if not options:
            return options
        if any(o.rgb is None for o in options):
            raise ValueError("semantics learned: every option needs its imagined rgb")
        shapes = {np.asarray(o.rgb).shape for o in options}
        if len(shapes) != 1:
            raise ValueError(f"semantics learned: imagined views of different sizes {sorted(shapes)}")
        rgbs = np.stack([np.asarray(o.rgb) for o in options])
        depths = None
        if all(o.depth is not None and np.asarray(o.depth).shape == rgbs.shape[1:3] for o in options):
            depths = np.stack([np.asarray(o.depth, np.float32) for o in options])
        sem = self.segmenter.category_maps(rgbs, depths)
        return [dataclasses.replace(o, semantic=sem[i]) for i, o in enumerate(options)]

    def score(self, options, keyframes, goal: Goal, *, embed=None) -> dict:
        """Every option's terms and total (what :meth:`choose` decides on); for reports and tests."""
        if self.semantics == "learned":
            options = self.learned_maps(options)
        checked = None
        if self.checks(goal):
            options, checked = self._skip_checked(options, goal)
        like_vlm = self.input_set == "vlm"
        if like_vlm:  # only what the VLM planner is shown: no depth, no poses, its keyframes
            options = [dataclasses.replace(o, depth=None) for o in options]
            keyframes = [dataclasses.replace(k, pose=None) for k in memory_subset(keyframes, self.max_memory)]
        n = len(options)
        T = np.zeros((n, 5))
        unexp = self._unexplored(options, keyframes)
        info = []
        nov = self._novelty(options, keyframes, embed)
        inst = self._instance_shares(options, goal)
        for i, o in enumerate(options):
            target, t_share, cooc, seen = self._semantic_terms(o.semantic, o.depth, goal)
            rec = {"target_share": t_share, "seen": seen}
            if inst is not None:
                i_share, best = inst[i]
                rec.update(instance_share=i_share, instance_similarity=best)
                target = self._target_term(i_share) or self.unmatched_target * target
            op = self._open(o.depth)
            T[i] = (target, cooc, 0.5 if op is None else op, 0.0 if nov is None else nov[i],
                    0.0 if unexp is None else unexp[i])
            if checked is not None:
                rec.update(target_centre=checked[i][0], skipped_checked=checked[i][1])
            info.append({**rec, "open_known": op is not None})
        if like_vlm:
            T[:, 2] = 0.0  # the open-space term is off, not "unknown depth" (0.5)
        W = np.array([self.w[t] for t in self.TERMS])
        C = T * W
        return {"terms": T, "contrib": C, "total": C.sum(axis=1), "info": info, "novelty_used": nov is not None,
                "unexplored_used": unexp is not None, "checked": len(self._checked) if checked is not None else None,
                "semantic_used": any(o.semantic is not None for o in options)}

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        if self._pending is not None:  # the previous cycle's agent walked to look at it: not the goal
            self._checked.append(self._pending)
            self._pending = None
        sc = self.score(options, keyframes, goal, embed=embed)
        total = sc["total"]
        best = np.flatnonzero(total >= total.max() - 1e-9)
        tie = len(best) > 1
        k = int(best[self._rng(step).integers(len(best))]) if tie else int(best[0])
        centre = sc["info"][k].get("target_centre")
        if centre is not None and sc["terms"][k, 0] > 0 and \
                float(np.hypot(*(centre - np.asarray(options[k].pose, np.float64)[:2]))) <= self.check_distance:
            self._pending = centre
        reason = self._reason(options, goal, sc, k, best)
        self.log.append({"step": int(step), "choice": int(options[k].index),
                         "scores": [round(float(x), 4) for x in total],
                         "terms": {t: [round(float(x), 4) for x in sc["terms"][:, j]]
                                   for j, t in enumerate(self.TERMS)},
                         "reason": reason, **({"checked": sc["checked"]} if sc["checked"] is not None else {})})
        return Decision(choice=int(options[k].index), reason=reason)

    def _reason(self, options, goal, sc, k, best) -> str:
        C, total, info = sc["contrib"], sc["total"], sc["info"]
        label = lambda i: f"view {options[i].index}"  # noqa: E731
        parts = []
        if info[k].get("instance_share", 0) > 0 and sc["terms"][k, 0] > 0:
            parts.append(f"the goal instance matched ({100 * info[k]['instance_share']:.1f}% of pixels, "
                         f"similarity {info[k]['instance_similarity']:.2f})")
        elif info[k]["target_share"] > 0 and sc["terms"][k, 0] > 0:
            parts.append(f"{goal.category} visible ({100 * info[k]['target_share']:.1f}% of pixels"
                         + (", not matched as the goal instance)" if "instance_share" in info[k] else ")"))
        skipped = [label(i) for i in range(len(options)) if info[i].get("skipped_checked")]
        if skipped:
            parts.append(f"{goal.category} already checked skipped in {', '.join(skipped)}")
        if info[k]["seen"]:
            parts.append(f"co-occurrence (objects >= {self.cooc_min_depth:g} m) "
                         + ", ".join(f"{c} {100 * s:.1f}%×{w:.2f}" for c, s, w in info[k]["seen"][:3])
                         + f" = {sc['terms'][k, 1]:.2f}")
        parts.append(f"open space {sc['terms'][k, 2]:.2f}" + ("" if info[k]["open_known"] else " (no depth)"))
        if sc["novelty_used"]:
            parts.append(f"novelty {sc['terms'][k, 3]:.2f}")
        if sc.get("unexplored_used"):
            parts.append(f"unexplored {sc['terms'][k, 4]:.2f}")
        others = [i for i in range(len(options)) if i != k]
        if len(best) > 1:
            decided = "a seeded tie-break between " + ", ".join(label(int(i)) for i in best)
        elif not others:
            decided = "the only option"
        else:
            r = max(others, key=lambda i: total[i])
            lead = C[k] - C[r]
            j = int(np.argmax(lead))
            decided = (f"{self.TERMS[j].replace('_', ' ')} (+{lead[j]:.2f} over {label(r)}, "
                       f"total {total[k]:.2f} vs {total[r]:.2f})")
        if not sc["semantic_used"]:
            parts.append("no semantic maps")
        return f"{label(k)}: " + "; ".join(parts) + f"; decided by {decided}"
