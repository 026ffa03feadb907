"""``random``: a random action each step, STOP with a small probability a step (the paper's Random row)."""

from __future__ import annotations

import numpy as np

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.agent.types import AgentOptions, Goal, odom_pose
from imaginenav_eval.agent.types import rounded as _r


class RandomAgent:
    name = "random"
    privileged: list[str] = []

    def __init__(self, spec: AgentOptions, stop_probability: float = 0.005):
        if not 0.0 <= stop_probability <= 1.0:
            raise ValueError(f"stop_probability {stop_probability}: must be within 0..1")
        self.spec = spec
        self.stop_probability = float(stop_probability)
        self._episodes = 0
        self._seed = None
        self.rng = np.random.default_rng(spec.seed)

    def seed(self, s: int) -> None:
        self._seed = int(s)

    def reset(self, goal: Goal, sensors=None, privileged=None) -> None:
        s = self._seed if self._seed is not None else [int(self.spec.seed) & 0xFFFFFFFF, self._episodes]
        self.rng = np.random.default_rng(s)
        self._seed = None
        self._episodes += 1
        self.steps = 0
        self.path: list[list[float]] = []

    def act(self, obs: dict) -> int:
        self.steps += 1
        self.path.append(_r(odom_pose(obs), 4))
        if self.rng.random() < self.stop_probability:
            return STOP
        return int(self.rng.choice((MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)))

    def episode_info(self) -> dict:
        return {"components": {"agent": "random", "stop_probability": self.stop_probability},
                "planning_cycles": 0, "keyframes": 0, "privileged": [],
                "trace": {"path": self.path, "cycles": [], "keyframes": []}}
