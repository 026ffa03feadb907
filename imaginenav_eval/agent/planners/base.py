"""The planners' common base: seeded randomness, the per-call log and stats, shared helpers."""

from __future__ import annotations

import math
import time

import numpy as np

from imaginenav_eval.agent.types import VIEW_STEP, Decision, Goal, Keyframe, Option

MAX_MEMORY = 12  # keyframes the VLM planner is shown by default (evenly spaced over the memory)


def memory_subset(keyframes: list[Keyframe], max_memory: int) -> list[Keyframe]:
    """The keyframes (with an image) the VLM planner is shown: all, or ``max_memory`` evenly spaced."""
    kfs = [k for k in keyframes if k.rgb is not None]
    if len(kfs) <= max_memory:
        return kfs
    if max_memory == 0:
        return []
    idx = np.unique(np.round(np.linspace(0, len(kfs) - 1, max_memory)).astype(int))
    return [kfs[i] for i in idx]


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def _direction_words(index: int) -> str:
    """How view ``index`` (60°·index to the left of the agent's heading) looks, in words."""
    deg = int(round(math.degrees(VIEW_STEP * index))) % 360
    if deg == 0:
        return "straight ahead"
    if deg == 180:
        return "behind you (180 degrees)"
    return f"{deg} degrees to your left" if deg < 180 else f"{360 - deg} degrees to your right"


class Planner:
    """Common bookkeeping: seeded randomness, a per-call log and the run's stats."""

    name = "planner"
    # whether choose() embeds the options' views with ``embed`` (a hint: the agent then encodes them in
    # one batch with the memory's waiting frames; a wrong hint costs time, never changes a result)
    embeds_options = False

    def __init__(self, seed: int = 0):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        self.seed = int(seed)
        self.privileged: list[str] = []
        self.log: list[dict] = []  # one record per choose() call, over the planner's lifetime
        self._n = {"calls": 0, "failures": 0, "fallbacks": 0, "prompt_tokens": 0, "completion_tokens": 0}
        self._lat_sum = 0.0
        self._lat_max = 0.0
        self._lat_max_ep = 0.0
        self._episodes = 0
        self._snap: dict = {}
        self._goal_text = False  # this episode's goal came with its category as text (inputs())
        self._goal_from_image = False  # ... or with the category the agent's segmenter read from the goal image

    def reset(self, seed: int | None = None) -> None:
        """A new episode: optionally a new seed; :meth:`stats` counts from here (its ``run`` part goes on)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
                raise ValueError(f"seed: expected an integer, got {seed!r}")
            self.seed = int(seed)
        self._snap = self._counters()
        self._lat_max_ep = 0.0
        self._episodes += 1
        self._goal_text = False
        self._goal_from_image = False

    def _counters(self) -> dict:
        """Every additive counter (episode figures are differences of these)."""
        return {**self._n, "latency_s_sum": self._lat_sum}

    def _cost(self, c: dict) -> float:
        return 0.0

    def _rng(self, step: int) -> np.random.Generator:
        # one stream per (seed, step, call of this episode): a decision does not depend on what the
        # planner did in earlier episodes (resume, shards and -j rely on that), yet two calls at one
        # step differ
        ep_call = self._n["calls"] - self._snap.get("calls", 0)
        return np.random.default_rng([self.seed & 0xFFFFFFFF, int(step) & 0xFFFFFFFF, ep_call])

    def choose(self, options: list[Option], keyframes: list[Keyframe], goal: Goal, *, step: int,
               embed=None) -> Decision:
        if not options:
            raise ValueError("planner: no options to choose from")
        from_image = getattr(goal, "category_source", "text") == "goal-image"
        self._goal_text = self._goal_text or (goal.category is not None and not from_image)
        self._goal_from_image = self._goal_from_image or (goal.category is not None and from_image)
        t0 = time.perf_counter()
        d = self._choose(list(options), list(keyframes or []), goal, step=step, embed=embed)
        lat = time.perf_counter() - t0
        if not d.latency_s:
            d.latency_s = lat
        self._n["calls"] += 1
        self._n["fallbacks"] += int(d.fallback)
        self._n["prompt_tokens"] += d.prompt_tokens
        self._n["completion_tokens"] += d.completion_tokens
        self._lat_sum += d.latency_s
        self._lat_max = max(self._lat_max, d.latency_s)
        self._lat_max_ep = max(self._lat_max_ep, d.latency_s)
        return d

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        raise NotImplementedError

    def inputs(self) -> list[str]:
        """Names of what the planner reads to decide (``imagined-rgb``, ``keyframe-poses``, ...)."""
        return []

    def preflight(self) -> dict | None:
        """Check the planner's service once before a run (the VLM server); None: nothing to check."""
        return None

    def stats(self) -> dict:
        """Counters since the last :meth:`reset` (the episode; everything if never reset): calls,
        failures, fallbacks, tokens, ``est_cost_usd``, latency sum/mean/max; ``run`` holds the same
        since the planner was made (its lifetime: one thread's share of a run)."""
        cur = self._counters()
        ep = {k: v - self._snap.get(k, 0) for k, v in cur.items()}

        def block(c, lat_max):
            return {**c, "est_cost_usd": self._cost(c), "latency_s_max": lat_max,
                    "latency_s_mean": c["latency_s_sum"] / c["calls"] if c["calls"] else 0.0}

        return {"planner": self.name, **block(ep, self._lat_max_ep), "privileged": list(self.privileged),
                "inputs": self.inputs(), "run": {**block(cur, self._lat_max), "episodes": self._episodes}}


GOAL_CATEGORY_FROM_IMAGE = "goal-category(segmented from goal-image)"
