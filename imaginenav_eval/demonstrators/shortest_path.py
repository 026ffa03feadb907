"""The oracle expert: shortest-path actions, with optional injected action noise.

With ``noise`` > 0 the action EXECUTED at a step is, with that probability, replaced by a random
MOVE_FORWARD / TURN_LEFT / TURN_RIGHT, while the action RECORDED for the frame is always the
expert's choice at the state actually visited — the corrective label behaviour cloning needs to
learn recoveries. The executed actions are kept in ``info["executed_actions"]``.
"""

from __future__ import annotations

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.sim.shortest_path import ShortestPathFollower


class ShortestPathDemonstrator:
    name = "shortest-path"

    def __init__(self, noise: float = 0.0, **_):
        if not 0.0 <= noise < 1.0:
            raise ValueError(f"action noise must be in [0, 1), got {noise}")
        self.noise = float(noise)

    def run(self, env, episode, rng) -> dict:
        """Play ``episode`` in ``env``; returns frames and labels (see ``collect``)."""
        obs = env.reset(episode)
        stop = 0.0 if episode.task != "pointnav" else env.success_distance * 0.5
        follower = ShortestPathFollower(env.house.navgrid, env.goal_field, stop_distance=stop)
        frames, labels, executed = [obs], [], []
        done = False
        while not done:
            expert = follower.next_action(env.pose)
            act = expert
            if self.noise > 0 and expert != STOP and rng.random() < self.noise:
                act = int(rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]))
            labels.append(expert)
            executed.append(act)
            obs, _, done, info = env.step(act)
            if not done:
                frames.append(obs)
        return {"frames": frames, "labels": labels, "executed": executed, "metrics": info["metrics"]}
