"""``imaginenav eval matcher``: SIFT against the learned instance matcher on the same InsINav frames.

For every InsINav episode of the split (or of its ``--seeds`` houses) the goal image is rendered as
the simulator gives it to the agent, then ``views`` frames toward the goal instance, ``views``
toward other instances of its category in the house and ``views`` at random navigable poses (the
``collect-instances`` view sampler: 0.5-4 m away, heading ± 25°, mostly level pitch), seeded per
episode. Each frame is classed by the simulator's instance map (used for scoring only):

* **goal** — the goal instance has at least 50 pixels at 128x128 (scaled) with a measured depth;
* **distractor** — the goal instance has no pixel, another instance of its category that looks different
  has 50;
* **twin** — the goal instance has no pixel, and the only same-category instances with 50 are its
  identical twins: the same model size and material variant (the chairs around one table share their
  variant; toilets have none): no appearance tells them apart;
* **without** — the goal instance has no pixel and no same-category instance 50;

frames with 1-49 goal pixels are left out (neither clearly seen nor absent). Both detectors see only
the goal image and the frame (RGB + depth), one frame at a time (no confirmation over steps):

* ``sift`` — :class:`~imaginenav_eval.agent.detector.SiftDetector` with its defaults;
* ``matcher`` — :class:`~imaginenav_eval.agent.matcher.MatcherDetector`'s single-frame decision: the
  segmenter's components of the goal image's (inferred) category, the best cosine similarity to the
  goal crop. Every component's (pixels, similarity) is kept, so any rule can be scored on the same
  predictions.

Reported: recall on goal frames, the false-alarm rate on distractor and on without frames, the share
of matcher detections that point at the goal instance (its component is mostly goal pixels), the
category inferred from the goal image against the episode's, 95 % bootstrap CIs over houses.
``tune=True`` (meant for ``--split grid-train`` houses the matcher was not trained on) chooses the
rule: the highest recall with distractor false alarms <= ``max_distractor_fa`` (the issue's 2 %)
and without false alarms <= ``max_without_fa``; written to ``rule.json`` for ``--matcher-rule``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_eval.sim import DEPTH_RANGE

N_BOOT = 1000
TRUTH_PIXELS_128 = 50
TUNE_PIXELS_128 = (10, 20, 30, 50, 100)
# 0.4 .. 0.95, then finer near 1 (a well-trained matcher separates its look-alikes up there)
TUNE_SIMILARITY = tuple(round(0.4 + 0.025 * i, 3) for i in range(23)) + (0.96, 0.97, 0.98, 0.99)
FRAME_CLASSES = ("goal", "distractor", "twin", "without")


def _look(obj) -> tuple:
    from imaginenav_eval.demonstrators.instances import instance_look

    return obj.category, instance_look(obj)


def _measured(depth):
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0) & (d < DEPTH_RANGE[1] - 1e-4)


def record_episode_frames(env, ep, views: int, rng, size: int) -> dict:
    """The goal image and the classed frames of one InsINav episode (see the module docstring)."""
    from imaginenav_eval.demonstrators.instances import random_pitch, seen_instances, view_pose_toward

    env.reset(ep)
    house = env.house
    goal_img = env.goal_image()
    goal_id = int(ep.goal_object_id)
    gobj = house.object(goal_id)
    others = [o for o in seen_instances(house) if o.category == gobj.category and o.id != goal_id]
    need = max(1, int(round(TRUTH_PIXELS_128 * size * size / (128 * 128))))
    poses = []
    for _ in range(views):
        p = view_pose_toward(house, gobj, rng)
        if p is not None:
            poses.append((p, random_pitch(rng)))
        if others:
            o = others[int(rng.integers(len(others)))]
            p = view_pose_toward(house, o, rng)
            if p is not None:
                poses.append((p, random_pitch(rng)))
        x, y = house.navgrid.sample_navigable(rng, 1)[0]
        poses.append((np.array([x, y, rng.uniform(-math.pi, math.pi)]), random_pitch(rng)))
    frames = []
    twin = {o.id: _look(o) == _look(gobj) for o in others}
    for pose, pitch in poses:
        v = env.renderer.render(pose[0], pose[1], pose[2], pitch=pitch, outputs=("rgb", "depth", "instance"))
        meas = _measured(v["depth"])
        inst = np.asarray(v["instance"])
        goal_px = int(((inst == goal_id) & meas).sum())
        seen = [o.id for o in others if int(((inst == o.id) & meas).sum()) >= need]
        if goal_px >= need:
            cls = "goal"
        elif goal_px > 0:
            continue
        elif seen:
            cls = "twin" if all(twin[i] for i in seen) else "distractor"
        else:
            cls = "without"
        frames.append({"rgb": v["rgb"], "depth": v["depth"], "goal_mask": (inst == goal_id) & meas, "class": cls,
                       "pose": pose, "pitch": pitch})
    return {"goal_image": goal_img, "frames": frames, "category": gobj.category, "scene_id": ep.scene_id,
            "episode_id": ep.episode_id}


def _rates(dets: np.ndarray, classes: np.ndarray, sel=None) -> dict:
    if sel is not None:
        dets, classes = dets[sel], classes[sel]
    out = {}
    for c, key in (("goal", "recall"), ("distractor", "distractor_false_alarms"), ("twin", "twin_false_alarms"),
                   ("without", "without_false_alarms")):
        m = classes == c
        out[key] = float(dets[m].mean()) if m.any() else math.nan
        out[f"{c}_frames"] = int(m.sum())
    return out


def _matcher_decisions(comps: list, px_need: int, sim: float) -> np.ndarray:
    """Per frame: whether any component with >= px_need pixels has similarity >= sim."""
    return np.array([any(n >= px_need and s >= sim for n, s, _ in fc) for fc in comps], bool)


def tune_match_rule(comps, classes, size: int, max_distractor_fa: float, max_without_fa: float) -> dict:
    grid = []
    for px in TUNE_PIXELS_128:
        need = max(1, int(round(px * size * size / (128 * 128))))
        for sim in TUNE_SIMILARITY:
            r = _rates(_matcher_decisions(comps, need, sim), classes)
            grid.append({"min_pixels_128": px, "min_similarity": sim, **{k: _num(v) for k, v in r.items()}})

    def val(r, k, bad):
        return bad if r[k] is None else r[k]

    ok = [r for r in grid if val(r, "distractor_false_alarms", 1.0) <= max_distractor_fa
          and val(r, "without_false_alarms", 1.0) <= max_without_fa]
    if ok:
        best = max(ok, key=lambda r: (val(r, "recall", -1.0), -r["min_similarity"], -r["min_pixels_128"]))
        why = (f"highest recall with same-category false alarms <= {100 * max_distractor_fa:g} % and other false "
               f"alarms <= {100 * max_without_fa:g} % of frames")
    else:
        best = min(grid, key=lambda r: (val(r, "distractor_false_alarms", 2.0), -val(r, "recall", -1.0)))
        why = "no rule met the false-alarm limits: the lowest same-category false-alarm rate"
    return {"min_pixels_128": best["min_pixels_128"], "min_similarity": best["min_similarity"], "why": why,
            "chosen": best, "grid": grid}


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def evaluate_matcher(matcher_ckpt, perception_ckpt, out, *, split: str = "grid-val", seeds=None, views: int = 4,
                     size: int = 128, seed: int = 0, rule: dict | None = None, device: str = "cpu",
                     overwrite: bool = False, progress: bool = True, tune: bool = False,
                     max_distractor_fa: float = 0.02, max_without_fa: float = 0.01, limit: int | None = None) -> dict:
    """Score SIFT and the matcher on the InsINav frames of ``split`` (module docstring); returns the summary card."""
    from tqdm import tqdm

    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_eval.agent.detector import MatcherDetector, SiftDetector
    from imaginenav_eval.agent.matcher import DEFAULT_MATCH_RULE, load_matcher
    from imaginenav_eval.agent.perception import Perception
    from imaginenav_eval.agent.types import Goal, Intrinsics
    from imaginenav_eval.evaluation.selection import select_episodes
    from imaginenav_eval.sim import CAMERA_HEIGHT, HFOV_DEG
    from imaginenav_eval.sim.env import NavEnv

    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out}: output already exists (pass --overwrite to replace it)")
    if views < 1:
        raise UserError(f"--views {views}: must be at least 1")
    rule = dict(rule or DEFAULT_MATCH_RULE)
    if seeds:  # houses by seed (e.g. grid-train houses the matcher was not trained on): 5 InsINav episodes each
        eps, source = select_episodes(None, None, ",".join(map(str, seeds)), "insinav", None, progress=False)
    else:
        eps, source = select_episodes(None, split, None, "insinav", None, progress=False)
    if not eps:
        raise UserError(f"--split {split}: no InsINav episodes")
    if limit:
        eps = eps[:limit]
    perception = Perception.from_checkpoint(perception_ckpt, device=device)
    matcher = load_matcher(matcher_ckpt, device=device)
    det = MatcherDetector(perception, matcher, **rule)
    sift = SiftDetector()
    intr = Intrinsics(width=size, height=size, hfov_deg=HFOV_DEG, camera_height=CAMERA_HEIGHT, depth_range=DEPTH_RANGE)
    env = NavEnv(width=size, height=size, outputs=("rgb", "depth", "instance"))
    classes, houses, sift_det, comps, correct_flags = [], [], [], [], []
    cat_right, examples = [], []
    t0 = time.perf_counter()
    pose0 = np.zeros(3)
    try:
        for k, ep in enumerate(tqdm(eps, desc="eval matcher", unit="episode", disable=not progress)):
            rng = np.random.default_rng([seed, k, 0x3A7C])
            rec = record_episode_frames(env, ep, views, rng, size)
            goal = Goal(task="insinav", category=None, category_index=None, image=rec["goal_image"])
            cat, g = det.goal_for(rec["goal_image"])
            cat_right.append(cat == rec["category"])
            for f in rec["frames"]:
                obs = {"rgb": f["rgb"], "depth": f["depth"], "pitch": f["pitch"]}
                sift_det.append(sift.detect(obs, goal, pose0, intr) is not None)
                fc = []
                if cat is not None:  # every component: any rule is scored on the same predictions
                    cs, sims = det.proposals(f["rgb"], f["depth"], cat, g, 1, DEPTH_RANGE[1])
                    fc = [(int(c.sum()), float(s), bool((c & f["goal_mask"]).sum() * 2 >= c.sum()))
                          for c, s in zip(cs, sims)]
                comps.append(fc)
                classes.append(f["class"])
                houses.append(rec["scene_id"])
                if not any(e["episode"] == k and e["class"] == f["class"] for e in examples[-8:]):
                    # the first frame of each class of each episode: the picture spreads over episodes
                    examples.append({**f, "goal_image": rec["goal_image"], "components": fc, "sift": sift_det[-1],
                                     "episode": k})
    finally:
        env.close()
    seconds = time.perf_counter() - t0
    classes = np.array(classes)
    sift_det = np.array(sift_det, bool)
    tuned = tune_match_rule(comps, classes, size, max_distractor_fa, max_without_fa) if tune else None
    if tuned is not None:
        rule.update(min_pixels_128=tuned["min_pixels_128"], min_similarity=tuned["min_similarity"])
    need = max(1, int(round(rule["min_pixels_128"] * size * size / (128 * 128))))
    m_det = _matcher_decisions(comps, need, rule["min_similarity"])
    # a detection points at the goal when its best qualifying component is mostly goal pixels
    for fc, d in zip(comps, m_det):
        if d:
            q = [c for c in fc if c[0] >= need and c[1] >= rule["min_similarity"]]
            correct_flags.append(max(q, key=lambda c: c[1])[2])
    uniq = sorted(set(houses))
    hs = np.array(houses)
    by_house = [np.flatnonzero(hs == h) for h in uniq]
    rng = np.random.default_rng(seed)
    boot = {"sift": [], "matcher": []}
    for _ in range(N_BOOT):
        sel = np.concatenate([by_house[i] for i in rng.integers(len(uniq), size=len(uniq))])
        boot["sift"].append(_rates(sift_det, classes, sel))
        boot["matcher"].append(_rates(m_det, classes, sel))

    def ci(name, key):
        v = np.array([b[key] for b in boot[name]], np.float64)
        v = v[np.isfinite(v)]
        return [float(np.quantile(v, 0.025)), float(np.quantile(v, 0.975))] if len(v) else [None, None]

    def block(name, dets):
        r = _rates(dets, classes)
        return {**{k: (_num(v) if isinstance(v, float) else v) for k, v in r.items()},
                **{f"{k}_ci95": ci(name, k) for k in ("recall", "distractor_false_alarms", "twin_false_alarms",
                                                       "without_false_alarms")}}

    res_sift, res_m = block("sift", sift_det), block("matcher", m_det)
    res_m["detections_on_goal"] = _num(np.mean(correct_flags)) if correct_flags else None
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        _examples_png(tmp / "examples.png", examples, need, rule["min_similarity"])
        card = make_card(
            "matcher-eval", config={"matcher": str(matcher_ckpt), "perception": str(perception_ckpt), "split": split,
                                    "seeds": list(seeds) if seeds else None, "views": views, "size": size,
                                    "seed": seed, "rule": rule, "truth_pixels_128": TRUTH_PIXELS_128,
                                    "bootstrap": {"resamples": N_BOOT, "seed": seed, "unit": "house"}},
            source=source, episodes=len(eps), houses=len(uniq), frames=int(len(classes)),
            frames_by_class={c: int((classes == c).sum()) for c in FRAME_CLASSES},
            goal_category_inferred=_num(np.mean(cat_right)), sift=res_sift, matcher=res_m,
            privileged="none: both detectors see the goal image and the frame (the instance map only scores)",
            seconds=round(seconds, 2), files=["summary.json", "summary.md", "examples.png"])
        if tuned is not None:
            card["tuned_rule"] = {"min_pixels_128": tuned["min_pixels_128"],
                                  "min_similarity": tuned["min_similarity"], "why": tuned["why"]}
            card["files"].append("rule.json")
            # where the rule was chosen: the split, or the houses' seeds (grid-train houses held out from training)
            where = {"seeds": source.get("seeds")} if seeds else {"split": split}
            write_json(tmp / "rule.json", {"min_pixels_128": tuned["min_pixels_128"],
                                           "min_similarity": tuned["min_similarity"], "confirm": int(rule["confirm"]),
                                           "why": tuned["why"], "chosen_on": {**where, "episodes": len(eps),
                                                                              "frames": int(len(classes)),
                                                                              "matcher": str(matcher_ckpt)},
                                           "chosen": tuned["chosen"], "grid": tuned["grid"]})
        write_json(tmp / "summary.json", card)
        (tmp / "summary.md").write_text(_markdown(card))
    return card


def _examples_png(path, examples, need: int, sim: float, n: int = 8) -> None:
    """Rows: goal image | frame with the goal instance outlined (cyan), the matcher's best similarities (green:
    accepted and on the goal, red: accepted elsewhere, grey: rejected) and the SIFT verdict. Goal frames first,
    then distractor frames."""
    import cv2

    from imaginenav_eval.agent.matcher import components

    rows = []
    for cls in ("goal", "distractor"):
        pool = [x for x in examples if x["class"] == cls]
        pick = np.unique(np.linspace(0, len(pool) - 1, min(n // 2, len(pool))).round().astype(int)) if pool else []
        for e in [pool[i] for i in pick]:
            frame = np.ascontiguousarray(e["rgb"]).copy()
            for i, (npx, s, on_goal) in enumerate(sorted(e["components"], key=lambda c: -c[1])[:4]):
                ok = npx >= need and s >= sim
                col = ((0, 200, 0) if on_goal else (230, 0, 0)) if ok else (150, 150, 150)
                cv2.putText(frame, f"{s:.2f}", (2, 10 + 10 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.3, col, 1)
            gm = e["goal_mask"].astype(np.uint8)
            for c in components(gm, 1):
                cnt, _ = cv2.findContours(c.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                cv2.drawContours(frame, cnt, -1, (255, 255, 0), 1)
            tag = f"{cls}: sift {'yes' if e['sift'] else 'no'}"
            cv2.putText(frame, tag, (2, frame.shape[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1)
            rows.append(np.concatenate([e["goal_image"], frame], axis=1))
    if rows:
        cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])


def _markdown(card: dict) -> str:
    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}"

    def ci(c):
        return f"[{pct(c[0])}, {pct(c[1])}]"

    seeds = card["config"].get("seeds")
    where = f"houses {seeds[0]}..{seeds[-1]}" if seeds else card["config"]["split"]
    lines = [f"# Instance matching on {where} ({card['episodes']} InsINav episodes, {card['houses']} "
             f"houses, {card['frames']} frames)", "",
             f"Frames by class: {card['frames_by_class']} (goal: the goal instance >= {TRUTH_PIXELS_128} px at "
             "128x128; distractor: no goal pixel, another instance of its category that looks different; twin: "
             "only identical twins of the goal in view; without: neither). One frame at a time, no confirmation. "
             "95 % bootstrap CIs over houses.", "",
             "| detector | recall on goal frames % | false alarms, same-category distractor % | false alarms, "
             "identical twin % | false alarms, without % |", "|---|---:|---:|---:|---:|"]
    for name in ("sift", "matcher"):
        r = card[name]
        lines.append(f"| {name} | {pct(r['recall'])} {ci(r['recall_ci95'])} | {pct(r['distractor_false_alarms'])} "
                     f"{ci(r['distractor_false_alarms_ci95'])} | {pct(r['twin_false_alarms'])} "
                     f"{ci(r['twin_false_alarms_ci95'])} | {pct(r['without_false_alarms'])} "
                     f"{ci(r['without_false_alarms_ci95'])} |")
    rule = card["config"]["rule"]
    lines += ["", f"Matcher rule: components >= {rule['min_pixels_128']:g} px at 128x128, cosine similarity >= "
              f"{rule['min_similarity']:g}. Its detections on the goal instance: "
              f"{pct(card['matcher']['detections_on_goal'])} %. "
              f"Goal category inferred from the goal image: {pct(card['goal_category_inferred'])} % of episodes."]
    if card.get("tuned_rule"):
        t = card["tuned_rule"]
        lines += ["", f"Tuned rule (rule.json, for `--matcher-rule`): {t['min_pixels_128']:g} px, similarity >= "
                  f"{t['min_similarity']:g} ({t['why']})."]
    return "\n".join(lines) + "\n"
