"""Baselines: random (seeded, reproducible) and FBE (frontier exploration), and make_agent."""

import pytest

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors
from imaginenav_eval.agent.types import PRIV_SEMANTIC_DETECTOR, AgentOptions, Goal
from imaginenav_eval.agents import make_agent
from imaginenav_eval.baselines import FBEAgent, RandomAgent
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_eval.sim.objects import CATEGORY_INDEX


@pytest.fixture(scope="module")
def small_house():
    house = generate_house(31)  # 4 rooms
    assert len(house.rooms) == 4
    return house, generate_episodes(house, 2, seed=1, task="objectnav")


def run(env, agent, ep, seed=None):
    obs = env.reset(ep)
    goal = Goal(task=ep.task, category=ep.object_category, category_index=CATEGORY_INDEX[ep.object_category])
    if seed is not None:
        agent.seed(seed)
    agent.reset(goal, SimSensors(env), SimPrivileged(env))
    actions, done = [], False
    while not done:
        a = agent.act(obs)
        actions.append(int(a))
        obs, _, done, _ = env.step(a)
    return actions, env.metrics(), agent.episode_info()


def test_random_is_reproducible_and_stops_at_random(small_house):
    house, eps = small_house
    env = NavEnv(render=False, max_steps=200)
    env.load_house(house)
    a1, _, _ = run(env, RandomAgent(AgentOptions(agent="random", seed=3)), eps[0])
    a2, _, _ = run(env, RandomAgent(AgentOptions(agent="random", seed=3)), eps[0])
    a3, _, _ = run(env, RandomAgent(AgentOptions(agent="random", seed=4)), eps[0])
    assert a1 == a2 and a1 != a3
    assert set(a1) <= {0, 1, 2, 3} and {1, 2, 3} <= set(a1)
    # the runner's per-episode seed wins over the spec's
    b1, _, _ = run(env, RandomAgent(AgentOptions(agent="random", seed=3)), eps[0], seed=77)
    b2, _, _ = run(env, RandomAgent(AgentOptions(agent="random", seed=9)), eps[0], seed=77)
    assert b1 == b2
    # stopping: with a high stop probability every episode ends with STOP well before the limit
    stops = [run(env, RandomAgent(AgentOptions(agent="random", seed=s), stop_probability=0.2), eps[0])[0]
             for s in range(5)]
    assert all(a[-1] == 0 and len(a) < 200 for a in stops) and len({len(a) for a in stops}) > 1
    _, _, info = run(env, RandomAgent(AgentOptions(agent="random")), eps[0])
    assert info["privileged"] == [] and len(info["trace"]["path"]) >= 1


def test_fbe_finds_the_target_in_a_small_house(small_house):
    house, eps = small_house
    env = NavEnv(width=64, height=64, max_steps=200)
    env.load_house(house)
    agent = make_agent(AgentOptions(agent="fbe"))
    assert isinstance(agent, FBEAgent)
    for ep in eps:
        actions, m, info = run(env, agent, ep)
        assert m["success"] == 1.0, (ep.episode_id, m, info["stop_reason"])
        assert actions[-1] == 0 and info["planning_cycles"] >= 1
        assert info["privileged"] == [PRIV_SEMANTIC_DETECTOR]
        assert info["map"]["free"] > 500 and info["map"]["occupied"] > 100
        assert info["trace"]["detections"]
    env.close()


def test_make_agent_dispatch_and_errors():
    assert isinstance(make_agent(AgentOptions(agent="random")), RandomAgent)
    with pytest.raises(UserError, match="--agent"):
        make_agent(AgentOptions(agent="teleporter"))
    # FBE with the semantic detector uses ground truth: refused where privileged components are not allowed
    with pytest.raises(UserError, match="privileged"):
        make_agent(AgentOptions(agent="fbe", detector="semantic"), privileged_ok=False)
    assert make_agent(AgentOptions(agent="fbe", detector="sift"), privileged_ok=False).privileged == []
    with pytest.raises(UserError, match="privileged"):
        make_agent(AgentOptions(agent="imaginenav", imagination="uniform", nvs="oracle", memory="none",
                             planner="random", controller="geometric", detector="sift"), privileged_ok=False)
    a = make_agent(AgentOptions(agent="imaginenav", imagination="uniform", nvs="warp", memory="none",
                             planner="random", controller="geometric", detector="sift"), privileged_ok=False)
    assert a.privileged == []
