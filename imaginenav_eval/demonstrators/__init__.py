"""Demonstrators that drive the simulator's agent and record trajectories (``collect-demos``).

- ``human-like`` (:mod:`.human_like`): explores like the Habitat-Web humans the paper learns
  from — looks around, heads for doors and unseen rooms, walks to the target once it sees it.
- ``shortest-path`` (:mod:`.shortest_path`): the oracle expert, optionally with injected action
  noise while the expert's corrective labels are recorded (PointNav behaviour cloning).

Both perceive the target through the simulator's semantic map: **privileged semantics**, the
stand-in for a human recognising objects. Say so wherever their numbers are reported.
"""

DEMONSTRATORS = ("human-like", "shortest-path")


def make_demonstrator(name: str, **kw):
    if name == "human-like":
        from imaginenav_eval.demonstrators.human_like import HumanLikeDemonstrator

        return HumanLikeDemonstrator(**kw)
    if name == "shortest-path":
        from imaginenav_eval.demonstrators.shortest_path import ShortestPathDemonstrator

        return ShortestPathDemonstrator(**kw)
    raise ValueError(f"unknown demonstrator {name!r}; choose one of {', '.join(DEMONSTRATORS)}")
