"""``random``: a seeded uniform choice among the options, for the ablations."""

from __future__ import annotations

from imaginenav_eval.agent.planners.base import Planner
from imaginenav_eval.agent.types import Decision


class RandomPlanner(Planner):
    """A seeded uniform choice among the options (the ablations' random planner)."""

    name = "random"

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        k = int(self._rng(step).integers(len(options)))
        self.log.append({"step": int(step), "choice": int(options[k].index)})
        return Decision(choice=int(options[k].index), reason=f"seeded uniform random choice (seed {self.seed})")
