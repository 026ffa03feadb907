"""The agents the runner can drive, in one table, and the one factory that builds them.

``imaginenav`` is the framework (:func:`imaginenav_eval.agent.agent.build_imaginenav`, from the
component tables); the baselines live in :mod:`imaginenav_eval.baselines`. Every entry is a
:class:`~imaginenav_eval.agent.types.Variant` whose factory takes the run's :class:`AgentOptions`.
"""

from __future__ import annotations

from imaginenav_eval.agent.types import PRIV_ORACLE_AGENT, AgentOptions, Variant, choose_variant, privileged_for


def _imaginenav(spec: AgentOptions, **parts):
    from imaginenav_eval.agent.agent import build_imaginenav

    return build_imaginenav(spec, **parts)


def _baseline(name: str):
    def make(spec: AgentOptions, **opts):
        import imaginenav_eval.baselines as b

        return getattr(b, name)(spec, **opts)

    return make


AGENTS = {
    "imaginenav": Variant(_imaginenav, "the ImagineNav++ framework (its components: --imagination ... --detector)"),
    "random": Variant(_baseline("RandomAgent"), "a random action each step"),
    "fbe": Variant(_baseline("FBEAgent"), "frontier-based exploration on a depth + odometry map (mapped baseline)"),
    "oracle": Variant(_baseline("OracleAgent"), "the simulator's shortest path: an upper bound",
                      privileged=(PRIV_ORACLE_AGENT,)),
}


def make_agent(spec: AgentOptions, privileged_ok: bool = True, **parts):
    """The agent ``spec.agent`` names (:data:`AGENTS`); ``parts`` go to its factory (the framework takes
    ``predictor``, ``pointnav``, ``encoder``, ``timing``, ``stop_distance``). With ``privileged_ok=False``
    an agent that declares privileged information on any task it serves is refused."""
    from imaginenav_data.errors import UserError

    agent = choose_variant(AGENTS, spec.agent, "--agent").factory(spec, **parts)
    if not privileged_ok:
        priv: list[str] = []
        for task in ("objectnav", "insinav"):
            try:
                names = privileged_for(agent, task)
            except ValueError:  # a detector that does not serve this task
                continue
            priv += [f"{p} on {task}" for p in names]
        if priv:
            raise UserError(f"--agent {spec.agent}: uses privileged information ({'; '.join(priv)}) "
                            "but privileged components were not allowed")
    return agent
