"""The ImagineNav++ agent: one readable loop composing the components (the paper's Fig. 2).

    agent = build_imaginenav(AgentOptions(imagination="uniform", nvs="warp", planner="offline",
                                  controller="geometric", memory="global", memory_encoder="stats"))
    agent.reset(goal, sensors, privileged)       # SimSensors / SimPrivileged on the runner's side
    while not done:
        obs, _, done, _ = env.step(agent.act(obs))
    agent.episode_info()                         # cycles, keyframes, planner stats, privileged, trace

Every step (:meth:`ImagineNavAgent.act`):

1. the memory takes in the observation (:mod:`memory`), the detector looks for the goal
   (:mod:`detector`); frames that need an embedding wait until the memory is next read (a planning
   cycle, or 32 frames) and are then embedded in one batch — the same frames, steps and order, at a
   fraction of the cost of one forward pass per step;
2. once the goal is seen the agent drives to its position (from the depth at the detection) and
   STOPs when the detection is nearer than ``stop_distance`` (0.9 m: the env's success is STOP
   within 0.1 m of a view point, i.e. within ~1 m of the object);
3. otherwise, when no sub-goal is active (the controller reported it reached, unreachable or stuck,
   or its ``cycle_steps`` budget — the paper's T-step rule — ran out) a planning cycle runs:
   panorama (6 views, no steps spent) → ``imagination.propose`` → ``nvs.fill`` →
   ``planner.choose(options, memory.keyframes(), goal)`` → ``controller.set_goal(chosen pose)``;
4. the controller gives the action.

When a cycle offers nothing (every waypoint was pulled back to within ``min_option_distance`` of the
agent: it is wedged in a corner, its disc touching an obstacle in all six directions), turning in
place changes nothing — the panorama already sees all round — so the agent turns towards the most
open of twelve bearings (30 degrees apart, from the same panorama's depth) and steps forward once,
then plans again.

The agent sees observations and the sensor rig only; components that use privileged information
(oracle NVS, oracle controller, semantic/instance detector, offline planner semantics) list it in
their ``privileged`` (or ``privileged_for(task)``), and the agent's ``privileged_for(task)`` is their
union (in every result). The runner enforces it: the agent gets only what that union opens
(:func:`imaginenav_eval.agent.sim_bridge.episode_inputs`), and the agent hands its privileged
handle only to the components that declare the simulator.
"""

from __future__ import annotations

import math
import time

import numpy as np

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.agent.types import AgentOptions, Goal, odom_pose, privileged_for, uses_simulator
from imaginenav_eval.agent.types import rounded as _r


def _union(lists) -> list[str]:
    out: list[str] = []
    for names in lists:
        for p in names or []:
            if p not in out:
                out.append(p)
    return out


class ImagineNavAgent:
    """The framework's loop over swappable components (see the module doc)."""

    name = "imaginenav"

    def __init__(self, spec: AgentOptions, imagination, nvs, memory, planner, controller, *,
                 detector_factory=None, embed=None, stop_distance: float = 0.9, approach_budget: int = 80,
                 max_approach_failures: int = 3, min_option_distance: float = 0.5, approach_standoff: float = 0.6,
                 timing: bool = False, feature_caches=()):
        self.spec = spec
        self.imagination = imagination
        self.nvs = nvs
        self.memory = memory
        self.planner = planner
        self.controller = controller
        self._detector_factory = detector_factory
        self._detectors: dict[str, object] = {}
        self.detector = None
        self.embed = embed  # embeds imagined views for the planner's novelty (the memory's encoder)
        self.stop_distance = float(stop_distance)
        self.approach_budget = int(approach_budget)
        self.min_option_distance = float(min_option_distance)
        self.approach_standoff = float(approach_standoff)
        self.max_approach_failures = int(max_approach_failures)
        self.timing = bool(timing)
        self.times: dict[str, list[float]] = {}
        self.clock = time.perf_counter  # the timers' clock (``bench agent`` sets time.process_time: CPU time)
        # models whose per-image feature caches are cleared every episode (Where2ImaginePredictor)
        self.feature_caches = list(feature_caches)
        enc = getattr(memory, "encoder", None)
        self._defer_memory = bool(getattr(memory, "_needs_embedding", False)) and enc is not None
        self.goal = None
        self.sensors = None
        self.privileged_access = None
        self.perception = None  # the learned perception's segmenter (build_imaginenav sets it), for its counters
        self._reset_state()

    # ------------------------------------------------------------------ bookkeeping
    @property
    def components(self) -> list:
        comps = [self.imagination, self.nvs, self.memory, self.planner, self.controller]
        return comps + ([self.detector] if self.detector is not None else [])

    @property
    def privileged(self) -> list[str]:
        """The privileges of the components now in use (the current episode's task)."""
        return self.privileged_for(self.goal.task) if self.goal is not None else _union(
            getattr(c, "privileged", None) for c in self.components)

    def privileged_for(self, task: str) -> list[str]:
        """The union of the components' privileges on ``task`` (its detector included): what the runner
        grants before :meth:`reset`."""
        comps = [self.imagination, self.nvs, self.memory, self.planner, self.controller, self._detector_for(task)]
        return _union(privileged_for(c, task) for c in comps)

    def _detector_for(self, task: str):
        if self._detector_factory is None:
            return None
        if task not in self._detectors:
            self._detectors[task] = self._detector_factory(task)
        return self._detectors[task]

    def describe(self) -> dict:
        d = {"agent": self.name}
        for role, c in (("imagination", self.imagination), ("nvs", self.nvs), ("memory", self.memory),
                        ("planner", self.planner), ("controller", self.controller), ("detector", self.detector)):
            d[role] = None if c is None else getattr(c, "name", type(c).__name__)
        enc = getattr(self.memory, "encoder", None)
        d["memory_encoder"] = None if enc is None else getattr(enc, "name", type(enc).__name__)
        return d

    def _tick(self, key: str, t0: float) -> None:
        if self.timing:
            self.times.setdefault(key, []).append(self.clock() - t0)

    def _reset_state(self) -> None:
        self.step = 0
        self.path: list[list[float]] = []
        self.cycles: list[dict] = []
        self.detections: list[dict] = []
        self.target: np.ndarray | None = None
        self.mode = "explore"  # explore | approach
        self.approach_failures = 0
        self.ignore_far_detections = False
        self.stop_reason = None
        self._cycle = None
        self._pending_memory: list[tuple] = []
        self._recovery: list[int] = []
        self._pano = None
        self.recoveries = 0

    # ------------------------------------------------------------------ the Agent protocol
    def seed(self, s: int) -> None:
        """Per-episode seed from the runner (the planner's random stream)."""
        if hasattr(self.planner, "reset"):
            self.planner.reset(seed=int(s) & 0x7FFFFFFF)

    def reset(self, goal: Goal, sensors, privileged=None) -> None:
        from imaginenav_eval.agent.matcher import infer_goal

        self.goal = goal
        self.sensors = sensors
        self.privileged_access = privileged
        self.detector = self._detector_for(goal.task)
        if hasattr(self.detector, "reset"):
            self.detector.reset()
        if callable(getattr(self.planner, "attach_detector", None)):  # the offline planner's instance target
            self.planner.attach_detector(self.detector)
        if callable(getattr(self.planner, "attach_camera", None)):  # the offline planner's checked targets
            self.planner.attach_camera(getattr(sensors, "intrinsics", None))
        self.memory.reset()
        if self.perception is not None:
            self.perception.reset_episode()
        # InsINav without the goal-category privilege: the category the segmenter sees in the goal image
        self.goal, self.inferred_category = infer_goal(goal, self.perception)
        for c in self.feature_caches:
            c.clear_cache()
        # the privileged handle goes only to the components that declare the simulator
        self.controller.reset(intrinsics=sensors.intrinsics,
                              privileged=privileged if uses_simulator(self.controller, goal.task) else None)
        self._reset_state()

    def act(self, obs: dict) -> int:
        self.step += 1
        pose = odom_pose(obs)
        self.path.append(_r(pose, 4))
        intr = self.sensors.intrinsics

        t0 = self.clock()
        if self._defer_memory:
            self._pending_memory.append((np.array(obs["rgb"], copy=True), pose, self.step))
            if len(self._pending_memory) >= self.MEMORY_BATCH:
                self._flush_memory()
        else:
            self.memory.add(obs["rgb"], pose, self.step)
        self._tick("memory", t0)

        det = None
        if self.detector is not None:
            t0 = self.clock()
            det = self.detector.detect(obs, self.goal, pose, intr)
            self._tick("detector", t0)
        if det is not None:
            self.detections.append({"step": self.step, "position": _r(det.position),
                                    "distance": round(float(det.distance), 3),
                                    "pixels": int(det.pixels), "score": round(float(det.score), 3)})
            if det.distance <= self.stop_distance:
                return self._stop("detected within stop distance", pose)
            if self.ignore_far_detections:
                pass
            elif self.mode != "approach" or self.target is None or \
                    float(np.hypot(*(np.asarray(det.position) - self.target))) > 0.3:
                self._recovery = []
                self._approach(np.asarray(det.position, np.float64)[:2], pose)

        if self._recovery and self.mode != "approach":
            return self._recovery.pop(0)

        t0 = self.clock()
        if self.mode == "approach":
            a = self.controller.act(obs, pose)
            if a is not None:
                self._tick("controller", t0)
                return a
            # the approach ended: close enough to where the target was seen, or it failed
            if float(np.hypot(*(pose[:2] - self.target))) <= self.stop_distance + 0.1:
                return self._stop(f"reached the detected target ({self.controller.status})", pose)
            self.approach_failures += 1
            self.mode, self.target = "explore", None
            # a target the controller failed to reach this often is left alone (it may be a false
            # detection behind a wall); a detection within the stop distance still stops
            self.ignore_far_detections = self.approach_failures >= self.max_approach_failures

        for _ in range(2):  # a sub-goal that ends at once gets one more cycle this step
            if self._cycle is None or self.controller.status != "moving":
                self._end_cycle()
                if not self._plan(obs, pose):
                    self._end_cycle("no-option")
                    return self._recover()  # every waypoint is next to the agent (see the module doc)
            a = self.controller.act(obs, pose)
            if a is not None:
                self._tick("controller", t0)
                return a
        self._end_cycle()
        return TURN_LEFT  # two sub-goals in a row ended where they began: look elsewhere

    MEMORY_BATCH = 32
    TURN_DEG = 30.0  # the action space's turn (NavEnv's turn_deg, Habitat's 30 degrees)

    def _recover(self) -> int:
        """Turn towards the most open bearing and step forward once (queued; see the module doc)."""
        from imaginenav_eval.agent.imagination import free_distance, obstacle_points

        self.recoveries += 1
        n = int(round(360.0 / self.TURN_DEG))
        try:
            pts = obstacle_points(self._pano["depth"], self.sensors.intrinsics)
        except (TypeError, KeyError, ValueError):
            return TURN_LEFT
        margin = float(getattr(self.imagination, "margin", 0.18))
        free = [free_distance(pts, math.radians(k * self.TURN_DEG), margin) for k in range(n)]
        # the most open bearing; among equally open ones (to 1 cm) the smallest turn, left first
        k = max(range(n), key=lambda i: (round(min(free[i], 5.0), 2), -min(i, n - i), i <= n // 2))
        turns = k if k <= n // 2 else k - n
        self._recovery = [TURN_LEFT] * turns if turns > 0 else [TURN_RIGHT] * (-turns)
        self._recovery.append(MOVE_FORWARD)
        return self._recovery.pop(0)

    def _flush_memory(self) -> None:
        """Embed the frames waiting for the memory in one batch and hand them over, in order."""
        if not self._pending_memory:
            return
        pending, self._pending_memory = self._pending_memory, []
        embs = self.memory.encoder.embed(np.stack([p[0] for p in pending]))
        for (rgb, pose, step), e in zip(pending, embs):
            self.memory.add(rgb, pose, step, embedding=e)

    def _prefetch(self, offered) -> None:
        """Hand the encoder's model, in one batch, the images the planning step is about to embed: the
        frames waiting for the memory and (when the planner compares them with the keyframes) the
        imagined views. One forward pass instead of two; the features are the same to the bit
        (:meth:`imaginenav_train.inference.Where2ImaginePredictor.prefetch`)."""
        model = getattr(getattr(self.memory, "encoder", None), "predictor", None)
        if model is None or model not in self.feature_caches or not callable(getattr(model, "prefetch", None)):
            return
        images = [p[0] for p in self._pending_memory]
        if self.embed is not None and getattr(self.planner, "embeds_options", False) and \
                all(o.rgb is not None for o in offered):
            images += [np.asarray(o.rgb) for o in offered]
        if len(images) >= 2 and len({im.shape for im in images}) == 1:
            model.prefetch(np.stack(images))

    def keyframes(self) -> list:
        """The memory's keyframes now (frames still waiting are taken in first)."""
        self._flush_memory()
        return self.memory.keyframes()

    def episode_info(self) -> dict:
        self._end_cycle()
        kfs = self.keyframes()
        ps = self.planner.stats() if hasattr(self.planner, "stats") else {}
        cs = self.controller.stats()
        ms = self.memory.stats() if hasattr(self.memory, "stats") else {}
        return {
            "components": self.describe(),
            "planning_cycles": len(self.cycles),
            "keyframes": len(kfs),
            "planner_calls": ps.get("calls", len(self.cycles)),
            "planner_latency_s": ps.get("latency_s_sum", 0.0),
            "prompt_tokens": ps.get("prompt_tokens", 0),
            "completion_tokens": ps.get("completion_tokens", 0),
            "planner_fallbacks": ps.get("fallbacks", 0),
            "planner": ps,
            "memory": {k: v for k, v in ms.items() if isinstance(v, (int, float, str, bool, type(None)))},
            "controller": cs,
            "controller_failures": cs.get("failures", 0),
            "detections": len(self.detections),
            "approach_failures": self.approach_failures,
            "recoveries": self.recoveries,
            "stop_reason": self.stop_reason,
            **({"perception": self.perception.stats()} if self.perception is not None else {}),
            **({"inferred_category": self.inferred_category} if getattr(self, "inferred_category", None) else {}),
            "privileged": self.privileged,
            "trace": {
                "path": self.path,
                "cycles": self.cycles,
                "keyframes": [{"step": int(k.step), "pose": _r(k.pose), "tier": k.tier} for k in kfs],
                "detections": self.detections,
                "subgoals": self.controller.records,
            },
        }

    # ------------------------------------------------------------------ the loop's pieces
    def _stop(self, why: str, pose) -> int:
        self._end_cycle()
        self.stop_reason = why
        return STOP

    def _approach(self, target: np.ndarray, pose) -> None:
        """Drive towards a detection: to a stand-off point ``approach_standoff`` short of it on the
        line from the agent (the detection is on the object's surface, inside an obstacle: a
        controller sent there keeps pushing into it)."""
        self._end_cycle()
        self.mode, self.target = "approach", target.copy()
        v = target - np.asarray(pose, np.float64)[:2]
        d = float(np.hypot(*v))
        goal = target - v / d * min(self.approach_standoff, d) if d > 1e-6 else target
        self.controller.set_goal(goal, budget=self.approach_budget)

    def _plan(self, obs: dict, pose: np.ndarray) -> bool:
        intr = self.sensors.intrinsics
        t0 = self.clock()
        pano = self._pano = self.sensors.panorama()
        self._tick("panorama", t0)
        self.controller.observe_panorama(pano, pose)
        t0 = self.clock()
        options = self.imagination.propose(pano, pose, intr)
        self._tick("imagination", t0)
        # a waypoint the depth pull-back left next to the agent leads nowhere (the controller would
        # report it reached at once): the planner chooses among the others; with none left the
        # cycle ends "no-option" and the agent turns to look elsewhere
        offered = [o for o in options
                   if float(np.hypot(*(np.asarray(o.pose[:2]) - pose[:2]))) >= self.min_option_distance]
        self._cycle = {"step": self.step, "pose": _r(pose, 4), "options": [_r(o.pose) for o in options],
                       "pulled_back": [bool(o.pulled_back) for o in options],
                       "hole_fraction": [None] * len(options), "offered": [],
                       "choice": None, "reason": "", "fallback": False, "latency_s": 0.0}
        if not offered:
            return False
        t0 = self.clock()
        handle = self.privileged_access if uses_simulator(self.nvs, self.goal.task) else None
        self.nvs.fill(offered, pano, pose, intr, privileged=handle)  # the views the planner sees
        self._tick("nvs", t0)
        self._cycle["hole_fraction"] = [round(float(o.hole_fraction), 3) if o in offered else None for o in options]
        t0 = self.clock()
        self._prefetch(offered)
        d = self.planner.choose(offered, self.keyframes(), self.goal, step=self.step, embed=self.embed)
        self._tick("planner", t0)
        # Decision.choice is an option's view index (Option.index), not a list position
        chosen = next((o for o in offered if int(o.index) == int(d.choice)), offered[0])
        choice = options.index(chosen)
        target = chosen.pose
        self.controller.set_goal(target, budget=self.spec.cycle_steps)
        self._cycle.update(offered=[int(o.index) for o in offered], choice=choice, reason=str(d.reason)[:300],
                           fallback=bool(d.fallback), latency_s=round(float(d.latency_s), 4))
        return True

    def _end_cycle(self, end: str | None = None) -> None:
        if self._cycle is None:
            return
        c = self._cycle
        c["end"] = end or (self.controller.status if self.controller.status != "moving" else "interrupted")
        c["steps"] = self.step - c["step"]
        self.cycles.append(c)
        self._cycle = None


# ---------------------------------------------------------------------------------------- factory
def _load_predictor(spec: AgentOptions):
    from imaginenav_data.errors import UserError

    if not spec.w2i:
        raise UserError("--w2i: the where2imagine imagination and the w2i memory encoder need a Where2Imagine "
                        "checkpoint (or choose --imagination uniform/none and --memory-encoder stats)")
    from imaginenav_train.inference import Where2ImaginePredictor

    return Where2ImaginePredictor.from_checkpoint(spec.w2i)


def build_imaginenav(spec: AgentOptions, *, predictor=None, pointnav=None, encoder=None, segmenter=None,
                     matcher=None, timing: bool = False, stop_distance: float = 0.9) -> ImagineNavAgent:
    """The ImagineNav++ agent of ``spec``. ``predictor`` (a Where2ImaginePredictor), ``pointnav`` (a
    PointNavRunner or checkpoint), ``encoder`` (a memory encoder) and ``segmenter`` (a
    :class:`~imaginenav_eval.agent.perception.Perception` or SegmenterRunner) override what the spec names
    (tests pass freshly initialised models), ``matcher`` (a MatcherRunner) too; otherwise checkpoints load
    from ``spec.w2i`` / ``spec.pointnav`` / ``spec.perception`` / ``spec.matcher``. One segmenter serves the
    learned detector and the planner's
    learned semantics."""
    from imaginenav_eval.agent.controller import CONTROLLERS
    from imaginenav_eval.agent.detector import make_detector
    from imaginenav_eval.agent.imagination import IMAGINATIONS
    from imaginenav_eval.agent.memory import MEMORIES, make_memory
    from imaginenav_eval.agent.nvs import make_nvs
    from imaginenav_eval.agent.planners import PLANNERS, make_planner
    from imaginenav_eval.agent.types import choose_variant

    # every component comes from its family's table; the parts they need are built once here
    imag_v = choose_variant(IMAGINATIONS, spec.imagination, "--imagination")
    mem_v = choose_variant(MEMORIES, spec.memory, "--memory")
    # every memory but none gets the encoder: the selective ones choose keyframes with it, and the
    # planner's novelty term compares the imagined views with the keyframes through it (full too)
    needs_w2i = "predictor" in imag_v.needs or (
        encoder is None and spec.memory != "none" and spec.memory_encoder == "w2i")
    if predictor is None and needs_w2i:
        predictor = _load_predictor(spec)
    imagination = imag_v.build(spec, predictor=predictor)
    nvs = make_nvs(spec.nvs)
    if encoder is None and spec.memory != "none":
        from imaginenav_eval.agent.encoders import make_encoder

        encoder = make_encoder(spec.memory_encoder, checkpoint=spec.w2i, predictor=predictor)
    memory = make_memory(spec.memory, encoder, **mem_v.options(spec))
    from imaginenav_eval.agent.perception import as_perception, load_perception, needs_perception, parse_rule

    perception = None
    if needs_perception(spec):
        perception = as_perception(segmenter) if segmenter is not None else load_perception(spec)
    plan_v = choose_variant(PLANNERS, spec.planner, "--planner")
    plan_parts = {"segmenter": perception} if "segmenter" in plan_v.needs and perception is not None else {}
    planner = make_planner(spec.planner, **plan_v.options(spec), **plan_parts)
    controller = choose_variant(CONTROLLERS, spec.controller, "--controller").build(
        spec, pointnav=pointnav if pointnav is not None else spec.pointnav)

    rule = parse_rule(spec.perception_rule)
    from imaginenav_eval.agent.matcher import load_spec_matcher, parse_match_rule

    if matcher is None:
        matcher = load_spec_matcher(spec)
    match_rule = parse_match_rule(spec.matcher_rule)

    def detector_factory(task: str):
        return make_detector(task, spec.detector, perception=perception, rule=rule, matcher=matcher,
                             match_rule=match_rule)

    embed = None if encoder is None else encoder.embed
    caches = []
    for m in (predictor, getattr(encoder, "predictor", None)):
        if m is not None and callable(getattr(m, "enable_cache", None)) and m not in caches:
            m.enable_cache()
            caches.append(m)
    agent = ImagineNavAgent(spec, imagination, nvs, memory, planner, controller, detector_factory=detector_factory,
                            embed=embed, stop_distance=stop_distance, timing=timing, feature_caches=caches)
    agent.perception = perception
    return agent
