"""``fbe``: frontier-based exploration on the odometry-frame occupancy map (Yamauchi 1997; the paper's
mapped FBE row), with the agent's detector and stopping rule."""

from __future__ import annotations

import numpy as np

from imaginenav_data.schema import STOP, TURN_LEFT
from imaginenav_eval.agent.types import AgentOptions, Goal, odom_pose, privileged_for
from imaginenav_eval.agent.types import rounded as _r


class FBEAgent:
    name = "fbe"

    def __init__(self, spec: AgentOptions, stop_distance: float = 0.9, target_budget: int = 60,
                 approach_budget: int = 80, min_frontier_cells: int = 6, min_frontier_distance: float = 0.6,
                 timing: bool = False, segmenter=None, matcher=None):
        from imaginenav_eval.agent.controller import GeometricController

        self.spec = spec
        self.stop_distance = float(stop_distance)
        self.target_budget = int(target_budget)
        self.approach_budget = int(approach_budget)
        self.min_frontier_cells = int(min_frontier_cells)
        self.min_frontier_distance = float(min_frontier_distance)
        self.controller = GeometricController()
        self._detectors: dict[str, object] = {}
        self.detector = None
        self.timing = timing
        from imaginenav_eval.agent.perception import as_perception

        # the learned detector's segmenter (loaded from spec.perception when not given), wrapped once: its goal-image
        # category cache and counters are shared by the detector and the goal's category
        self._segmenter = None if segmenter is None else as_perception(segmenter)
        self._matcher = matcher  # the InsINav matcher's (loaded from spec.matcher when not given)

    @property
    def privileged(self) -> list[str]:
        return privileged_for(self.detector, self.goal.task) if self.detector is not None else []

    def privileged_for(self, task: str) -> list[str]:
        """Only the detector's (the map comes from depth and odometry)."""
        return privileged_for(self._detector_for(task), task)

    def _detector_for(self, task: str):
        from imaginenav_eval.agent.detector import make_detector

        if task not in self._detectors:
            perception = rule = matcher = match_rule = None
            spec = self.spec
            uses_matcher = task == "insinav" and (spec.detector == "matcher" or (spec.detector == "learned"
                                                                                 and spec.matcher))
            if (spec.detector == "learned" and task == "objectnav") or uses_matcher:
                from imaginenav_eval.agent.perception import load_perception, parse_rule

                if self._segmenter is None:
                    self._segmenter = load_perception(spec)
                perception, rule = self._segmenter, parse_rule(spec.perception_rule)
            if uses_matcher:
                from imaginenav_eval.agent.matcher import load_spec_matcher, parse_match_rule

                if self._matcher is None:
                    self._matcher = load_spec_matcher(spec)
                matcher, match_rule = self._matcher, parse_match_rule(spec.matcher_rule)
            self._detectors[task] = make_detector(task, spec.detector, perception=perception, rule=rule,
                                                  matcher=matcher, match_rule=match_rule)
        return self._detectors[task]

    def reset(self, goal: Goal, sensors, privileged=None) -> None:
        from imaginenav_eval.agent.matcher import infer_goal

        self.detector = self._detector_for(goal.task)
        # InsINav without the goal-category privilege: the category the segmenter sees in the goal image
        self.goal, self.inferred_category = infer_goal(goal, self._segmenter)
        self.sensors = sensors
        if hasattr(self.detector, "reset"):  # the learned detector's confirmation history
            self.detector.reset()
        self.controller.reset(intrinsics=sensors.intrinsics)  # no privileged access: it maps from depth
        self.steps = 0
        self.mode = "explore"
        self.target = None
        self.blacklist: list[np.ndarray] = []
        self.path: list[list[float]] = []
        self.cycles: list[dict] = []
        self.detections: list[dict] = []
        self.approach_failures = 0
        self.stop_reason = None
        self._no_frontier = 0

    def act(self, obs: dict) -> int:
        self.steps += 1
        pose = odom_pose(obs)
        self.path.append(_r(pose, 4))
        det = self.detector.detect(obs, self.goal, pose, self.sensors.intrinsics)
        if det is not None:
            self.detections.append({"step": self.steps, "position": _r(det.position),
                                    "distance": round(float(det.distance), 3)})
            if det.distance <= self.stop_distance:
                self.stop_reason = "detected within stop distance"
                return STOP
            if self.approach_failures < 3 and (self.mode != "approach" or float(
                    np.hypot(*(np.asarray(det.position)[:2] - self.target))) > 0.3):
                self.mode, self.target = "approach", np.asarray(det.position, np.float64)[:2].copy()
                v = self.target - pose[:2]  # a stand-off point short of the detection, as the agent does
                d = float(np.hypot(*v))
                goal = self.target - v / d * min(0.6, d) if d > 1e-6 else self.target
                self.controller.set_goal(goal, budget=self.approach_budget)
        if self.mode == "approach":
            a = self.controller.act(obs, pose)
            if a is not None:
                return a
            if float(np.hypot(*(pose[:2] - self.target))) <= self.stop_distance + 0.1:
                self.stop_reason = "reached the detected target"
                return STOP
            self.approach_failures += 1
            self.mode, self.target = "explore", None
        for _ in range(2):
            if self.controller.status != "moving" or self.target is None:
                if self.target is not None and self.controller.status != "reached":
                    self.blacklist.append(self.target.copy())
                if not self._new_frontier(pose) and self.blacklist:
                    self.blacklist = []  # everything left was blacklisted: give those another try
                    self._new_frontier(pose)
                if self.target is None:
                    self._no_frontier += 1
                    if self._no_frontier > 12:  # a full turn of looking found nothing left to explore
                        self.stop_reason = "no frontier left"
                        return STOP
                    return TURN_LEFT
                self._no_frontier = 0
            a = self.controller.act(obs, pose)
            if a is not None:
                return a
        return TURN_LEFT

    def _new_frontier(self, pose) -> bool:
        """Panorama into the map, then the nearest reachable frontier as the new target."""
        from imaginenav_eval.agent.occupancy import plan_field

        m = self.controller.map
        self.controller.observe_panorama(self.sensors.panorama(), pose)
        self.target = None
        fronts = m.frontiers(min_cells=self.min_frontier_cells)
        if not fronts:
            return False
        field, win, _ = plan_field(m, pose[:2], pose[:2], radius=self.controller.radius, pad_m=0.5, whole_map=True)
        if field is None:
            return False
        r0, r1, c0, c1 = win
        best = None
        for f in fronts:
            r, c = f["cells"]
            ok = (r >= r0) & (r < r1) & (c >= c0) & (c < c1)
            if not ok.any():
                continue
            d = field[r[ok] - r0, c[ok] - c0]
            if not np.isfinite(d).any():
                continue
            x, y = m.cell_center(r[ok], c[ok])
            # aim at the cluster's cell nearest its centroid (a real frontier cell, not a point in the unknown)
            k = int(np.argmin(np.hypot(x - f["centroid"][0], y - f["centroid"][1])))
            tgt = np.array([float(x[k]), float(y[k])])
            if any(float(np.hypot(*(tgt - b))) < 0.5 for b in self.blacklist):
                continue
            dist = float(np.nanmin(np.where(np.isfinite(d), d, np.nan)))
            key = (dist < self.min_frontier_distance, dist)
            if best is None or key < best[0]:
                best = (key, tgt, f["size"], dist)
        if best is None:
            return False
        _, tgt, size, dist = best
        self.target = tgt
        self.controller.set_goal(tgt, budget=self.target_budget)
        self.cycles.append({"step": self.steps, "pose": _r(pose, 4), "options": [_r(tgt)], "choice": 0,
                            "reason": f"nearest frontier: {size} cells, {dist:.2f} m by path ({len(fronts)} clusters)"})
        return True

    def episode_info(self) -> dict:
        cs = self.controller.stats()
        return {"components": {"agent": "fbe", "controller": "geometric",
                               "detector": getattr(self.detector, "name", None)},
                "planning_cycles": len(self.cycles), "keyframes": 0, "controller": cs,
                "controller_failures": cs.get("failures", 0), "detections": len(self.detections),
                "approach_failures": self.approach_failures, "stop_reason": self.stop_reason,
                "map": self.controller.map.counts(), "privileged": self.privileged,
                **({"inferred_category": self.inferred_category} if self.inferred_category else {}),
                "trace": {"path": self.path, "cycles": self.cycles, "keyframes": [], "detections": self.detections,
                          "subgoals": self.controller.records}}
