"""``oracle``: the simulator's shortest path to the goal (privileged): an upper bound that checks the
runner and the metrics (SR ~ 1, SPL ~ 1), not an ImagineNav++ component."""

from __future__ import annotations

from imaginenav_eval.agent.types import PRIV_ORACLE_AGENT


class OracleAgent:
    """Upper-bound agent: follows the simulator's shortest path to the goal and stops (privileged).

    Not an ImagineNav++ component — a sanity check of the runner and the metrics (SR ≈ 1, SPL ≈ 1).
    """

    name = "oracle"

    def __init__(self, spec=None):
        self.privileged = [PRIV_ORACLE_AGENT]
        self._follower = None

    def reset(self, goal, sensors, privileged=None):
        if privileged is None:
            raise RuntimeError("the oracle agent needs privileged access")
        self._privileged = privileged
        self._odom = []

    def act(self, obs) -> int:
        from imaginenav_eval.agent.types import odom_pose

        self._odom.append(odom_pose(obs).round(4).tolist())
        return self._privileged.goal_action(stop_distance=0.05)

    def episode_info(self) -> dict:
        return {"components": {"agent": "oracle"}, "planning_cycles": 0,
                "trace": {"path": self._odom, "cycles": [], "keyframes": []}}
