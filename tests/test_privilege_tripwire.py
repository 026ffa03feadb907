"""Privileged information is enforced, not promised.

The runner gives an agent exactly what its components declare (``episode_inputs``): observations
without the true pose and without label maps, panoramas of RGB and depth only, a goal without the
instance id (and, on InsINav, without the category text), and a privileged handle that raises on
any use. The tripwire runs EVERY configuration of the CLI's choices whose privileged list is empty
through ``run_episode`` with a spy that records what reached the agent; each must finish its
episode and must have seen nothing more (with the learned perception on ObjectNav - ``--detector learned``,
``--planner-semantics learned``, an untrained segmenter - every NVS, planner and controller, each
imagination and memory). Before the enforcement the runner handed every agent the
raw observation (``pose``, ``semantic``, ``instance``), full panoramas and a working simulator
handle, whatever it declared.
"""

import itertools
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner
from vlm_fake_server import FakeVLMServer, answer

from imaginenav_eval.agent.agent import build_imaginenav
from imaginenav_eval.agent.sim_bridge import NoPrivilegedAccess, PrivilegeError, SimPrivileged
from imaginenav_eval.agent.types import PRIV_GOAL_CATEGORY, PRIV_INSTANCE_DETECTOR, AgentOptions, privileged_for
from imaginenav_eval.agents import make_agent
from imaginenav_eval.cli.app import app
from imaginenav_eval.evaluation.episode import run_episode
from imaginenav_eval.evaluation.run_config import choices
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes, generate_split_episodes, save_episodes
from imaginenav_eval.sim.house_generator import generate_house

SIZE = 64
PRIVILEGED_KEYS = {"pose", "semantic", "instance"}


@pytest.fixture(scope="module")
def world():
    house = generate_house(31)
    eps = {"objectnav": generate_episodes(house, 1, seed=2, task="objectnav")[0],
           "insinav": generate_episodes(house, 1, seed=2, task="insinav")[0]}
    env = NavEnv(width=SIZE, height=SIZE, max_steps=5)
    env.load_house(house)
    yield eps, env
    env.close()


@pytest.fixture(scope="module")
def vlm_url():
    with FakeVLMServer(default=answer(2, "the hallway looks open")) as srv:
        yield srv.base_url


class Spy:
    """Wraps an agent and records what the runner hands it."""

    def __init__(self, agent):
        self.agent = agent
        self.name = agent.name
        self.obs_keys: set = set()
        self.pano_keys: set = set()
        self.goal = None
        self.handle = None

    @property
    def privileged(self):
        return self.agent.privileged

    def privileged_for(self, task):
        return privileged_for(self.agent, task)

    def seed(self, s):
        if callable(getattr(self.agent, "seed", None)):
            self.agent.seed(s)

    def reset(self, goal, sensors, privileged=None):
        self.goal, self.handle = goal, privileged
        render = sensors.panorama

        def panorama():
            p = render()
            self.pano_keys |= set(p)
            return p

        sensors.panorama = panorama
        self.agent.reset(goal, sensors, privileged)

    def act(self, obs):
        self.obs_keys |= set(obs)
        return self.agent.act(obs)

    def episode_info(self):
        return self.agent.episode_info()


@pytest.fixture(scope="module")
def small_models(models, segmenter, matcher):
    """The untrained models, Where2Imagine at 16 px input: the sweep's ~1,200 backbone passes stay cheap; an
    untrained perception segmenter (16 px input) for the learned detector and planner semantics, and an untrained
    instance matcher for the InsINav matcher detector."""
    from imaginenav_train.inference import Where2ImaginePredictor

    pred, runner = models[:2]
    return Where2ImaginePredictor(pred.model, {**pred.config, "input_size": 16}), runner, segmenter, matcher


@pytest.fixture(scope="module")
def matcher():
    """A freshly initialised instance matcher (width 8, 16 px crops)."""
    import torch

    from imaginenav_train.matcher import MatcherRunner, build_matcher

    torch.manual_seed(0)
    cfg = {"kind": "matcher", "width": 8, "embedding_dim": 16, "input_size": 16, "crop_size": 16}
    return MatcherRunner(build_matcher(cfg), cfg)


@pytest.fixture(scope="module")
def segmenter():
    """A freshly initialised LR-ASPP segmenter over the simulator's perception classes, 16 px input."""
    import torch

    from imaginenav_eval.agent.perception import Perception
    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES
    from imaginenav_train.perception import SegmenterRunner, build_segmenter

    torch.manual_seed(0)
    cfg = {"kind": "perception", "arch": "lraspp", "inputs": "rgb", "input_size": 16,
           "classes": list(PERCEPTION_CLASSES)}
    return Perception(SegmenterRunner(build_segmenter(cfg), cfg))


def _build(spec, models):
    pred, runner = models[:2]
    seg = models[2] if len(models) > 2 else None
    match = models[3] if len(models) > 3 else None
    if spec.agent != "imaginenav":
        return make_agent(spec, **({"segmenter": seg, "matcher": match} if spec.agent == "fbe" and seg is not None
                                   else {}))
    return build_imaginenav(spec, predictor=pred, pointnav=runner() if spec.controller == "learned" else None,
                            segmenter=seg, matcher=match)


def _configs(vlm_url):
    """(task, spec) for every combination of the CLI's choices (the oracle agent aside; on InsINav
    detector auto is sift, so sift is not repeated, and so is learned, which is sift there). With the
    learned detector on ObjectNav the offline planner comes with both --planner-semantics."""
    vlm = {"base_url": vlm_url, "model": "fake-vlm", "api_key_env": None, "timeout_s": 5, "retries": 0}
    for task, detector in (("objectnav", "auto"), ("objectnav", "learned"), ("insinav", "auto"),
                           ("insinav", "instance-oracle"), ("insinav", "matcher")):
        for agent in ("random", "fbe"):
            yield task, AgentOptions(agent=agent, detector=detector)
        for imag, nvs, mem, planner, ctrl in itertools.product(
                *(choices()[k] for k in ("imagination", "nvs", "memory", "planner", "controller"))):
            # learned perception meets the NVS (the views it segments), the planner (its semantics) and the
            # controller (the handle) in every combination; imagination and memory only choose which views and
            # keyframes there are: each of them is swept with the others' default (where2imagine, global)
            if detector in ("learned", "matcher") and imag != "where2imagine" and mem != "global":
                continue
            learned = planner == "offline" and detector in ("learned", "matcher")
            for sem in ("truth", "learned") if learned else ("truth",):
                # the planner's instance target (the matcher on the imagined views) meets every NVS and controller
                both = detector == "matcher" and sem == "learned" and imag == "where2imagine" and mem == "global"
                targets = ("category", "instance") if both else ("category",)
                for target in targets:
                    yield task, AgentOptions(imagination=imag, nvs=nvs, memory=mem, planner=planner, controller=ctrl,
                                             detector=detector, memory_encoder="w2i", cycle_steps=4,
                                             planner_semantics=sem, planner_target=target,
                                             vlm=vlm if planner == "vlm" else {})


_DECLARED_CACHE: dict = {}  # (role, kind, task) -> that component's declaration, shared by all _declared calls


def _declared(spec, task, vlm_url, cache=None, segmenter=None, matcher=None):
    """The union of the components' own declarations on ``task`` (each kind built once, by the same
    factories the agent uses), so that only the unprivileged configurations need a whole agent."""
    cache = _DECLARED_CACHE if cache is None else cache
    from imaginenav_eval.agent.controller import make_controller
    from imaginenav_eval.agent.detector import make_detector
    from imaginenav_eval.agent.nvs import make_nvs
    from imaginenav_eval.agent.planners import make_planner

    if spec.agent != "imaginenav":
        return None  # baselines are cheap to build: ask the agent itself
    def planner(k):
        if k == "vlm":
            return make_planner(k, base_url=vlm_url, model="m", api_key_env=None)
        if k == "offline" and spec.planner_semantics == "learned":
            return make_planner(k, semantics="learned", segmenter=segmenter, target=spec.planner_target)
        return make_planner(k)

    makers = {"nvs": lambda k: make_nvs(k), "planner": planner,
              "controller": lambda k: make_controller(k, pointnav=None) if k != "learned" else None,
              "detector": lambda k: make_detector(task, k, perception=segmenter, matcher=matcher)}
    out = set()
    for role, make in makers.items():
        kind = getattr(spec, role)
        key = (role, kind, task) + ((spec.planner_semantics, spec.planner_target) if role == "planner" else ())
        if key not in cache:
            cache[key] = set(privileged_for(make(kind), task))
        out |= cache[key]
    return out


def _unprivileged(models, vlm_url):
    out = []
    for task, spec in _configs(vlm_url):
        declared = _declared(spec, task, vlm_url, segmenter=models[2] if len(models) > 2 else None,
                             matcher=models[3] if len(models) > 3 else None)
        if declared:
            continue
        agent = _build(spec, models)
        if not privileged_for(agent, task):
            out.append((task, spec, agent))
        else:
            assert declared is None, (task, spec, privileged_for(agent, task))  # the components agree with the agent
    return out


@pytest.mark.long
def test_every_unprivileged_configuration_runs_on_stripped_inputs(world, small_models, vlm_url):
    eps, env = world
    configs = _unprivileged(small_models, vlm_url)
    # the framework with warp/none NVS, the vlm/random planners and a non-oracle controller on InsINav
    # (SIFT detector), and the random agent and FBE with SIFT: all must be in the sweep
    # 5 imaginations (where2imagine, uniform, none and the controls uniform-w2i, train-mean) x 2 NVS x 5 memories
    # x 2 planners x 2 controllers on InsINav; random on ObjectNav and on InsINav (under either detector
    # option: it uses none), FBE with SIFT on InsINav. With learned perception on ObjectNav (--detector learned,
    # and the offline planner with --planner-semantics learned): every NVS x planner x controller, random
    # and FBE: the non-privileged framework (the --perception-preset learned runs) is in the sweep; (5 + 5 - 1)
    # imagination/memory pairs x 2 NVS x 3 planners x 2 controllers + random + FBE
    # the InsINav matcher (--detector matcher, the segmenter's proposals, the goal's category from the goal
    # image) with the same sweep as the learned detector on ObjectNav: 110 more; and the offline planner's instance
    # target (--planner-target instance: the matcher on the imagined views) with every NVS x controller: 4 more
    assert len(configs) == 204 + 110 + 110 + 4, len(configs)
    assert {s.agent for _, s, _ in configs} == {"imaginenav", "random", "fbe"}
    learned = [(t, s) for t, s, _ in configs if t == "objectnav" and s.detector == "learned"]
    assert len(learned) == 110
    matched = [(t, s) for t, s, _ in configs if t == "insinav" and s.detector == "matcher"]
    assert len(matched) == 110 + 4
    assert sum(s.planner_target == "instance" for _, s in matched) == 4
    assert any(s.planner == "offline" and s.planner_semantics == "learned" and s.nvs == "warp" for _, s in matched)
    assert any(s.planner == "offline" and s.planner_semantics == "learned" and s.nvs == "warp"
               and s.controller == "geometric" and s.imagination == "where2imagine" and s.memory == "global"
               for _, s in learned)
    for task, spec, agent in configs:
        spy = Spy(agent)
        rec = run_episode(env, spy, eps[task], 0, spec_seed=0)
        what = f"{task} {spec.to_json()}"
        assert rec["privileged"] == [], what
        assert rec["steps"] >= 1, what
        assert not spy.obs_keys & PRIVILEGED_KEYS, (what, spy.obs_keys)
        assert {"rgb", "depth", "gps", "compass"} <= spy.obs_keys, what
        assert spy.pano_keys <= {"rgb", "depth"}, (what, spy.pano_keys)
        assert isinstance(spy.handle, NoPrivilegedAccess), what
        assert spy.goal.instance_id is None, what
        if spec.agent == "imaginenav" and spec.detector == "learned":  # the segmenter saw every frame instead
            assert rec["info"]["perception"]["step_calls"] == rec["steps"], what
        if task == "insinav":
            assert spy.goal.category is None and "objectgoal" not in spy.obs_keys, what
            assert spy.goal.image is not None, what


def test_a_component_that_declares_nothing_cannot_reach_the_simulator(world):
    """An agent that lies about its privileges fails loudly instead of reading simulator state."""
    eps, env = world

    class Sneaky:
        name = "sneaky"
        privileged: list = []

        def __init__(self, reach):
            self.reach = reach

        def reset(self, goal, sensors, privileged=None):
            self.handle, self.sensors = privileged, sensors

        def act(self, obs):
            return self.reach(self, obs)

        def episode_info(self):
            return {}

    with pytest.raises(PrivilegeError):
        run_episode(env, Sneaky(lambda a, obs: a.handle.render_odom([0.0, 0.0, 0.0])), eps["objectnav"], 0, 0)
    with pytest.raises(PrivilegeError):
        run_episode(env, Sneaky(lambda a, obs: a.handle.shortest_path_action([1.0, 0.0])), eps["objectnav"], 0, 0)
    with pytest.raises(KeyError):
        run_episode(env, Sneaky(lambda a, obs: int(obs["semantic"].max() > 0)), eps["objectnav"], 0, 0)
    with pytest.raises(KeyError):
        run_episode(env, Sneaky(lambda a, obs: int(obs["pose"][0] > 0)), eps["objectnav"], 0, 0)
    with pytest.raises(KeyError):
        run_episode(env, Sneaky(lambda a, obs: int(a.sensors.panorama()["instance"].max() > 0)),
                    eps["insinav"], 0, 0)
    # the rig holds no reference to the env as an attribute
    sneaky = Sneaky(lambda a, obs: 0)
    run_episode(env, sneaky, eps["objectnav"], 0, 0)
    assert not any(v is env for v in vars(sneaky.sensors).values())


def test_declared_privileges_open_exactly_their_inputs(world, models, vlm_url):
    """instance-oracle opens the instance maps and the goal's instance id (not the semantic map, not
    the simulator); the offline planner on InsINav declares the goal's category text and gets it."""
    eps, env = world
    spec = AgentOptions(imagination="uniform", nvs="warp", memory="none", planner="random", controller="geometric",
                     detector="instance-oracle", cycle_steps=4)
    spy = Spy(_build(spec, models))
    rec = run_episode(env, spy, eps["insinav"], 0, spec_seed=0)
    assert rec["privileged"] == [PRIV_INSTANCE_DETECTOR]
    assert "instance" in spy.obs_keys and not spy.obs_keys & {"semantic", "pose"}
    assert spy.pano_keys == {"rgb", "depth", "instance"}
    assert spy.goal.instance_id == eps["insinav"].goal_object_id and spy.goal.category is None
    assert isinstance(spy.handle, NoPrivilegedAccess)

    spec = AgentOptions(imagination="uniform", nvs="oracle", memory="none", planner="offline", controller="geometric",
                     cycle_steps=4)
    spy = Spy(_build(spec, models))
    rec = run_episode(env, spy, eps["insinav"], 0, spec_seed=0)
    assert PRIV_GOAL_CATEGORY in rec["privileged"]
    assert spy.goal.category == eps["insinav"].object_category and "objectgoal" in spy.obs_keys
    assert isinstance(spy.handle, SimPrivileged) and spy.pano_keys == {"rgb", "depth", "semantic"}
    assert set(spy.handle.render_odom([0.0, 0.0, 1.57])) == {"rgb", "depth", "semantic"}


def test_instance_oracle_detector_through_imaginenav_eval(tmp_path):
    """``--detector instance-oracle`` once failed in every episode run through the runner (the goal
    lacked its instance id) while the summary said "privileged: none"."""
    eps, houses, _ = generate_split_episodes([3], {"insinav": 2}, 0, progress=False)
    path = tmp_path / "eps.json.gz"
    save_episodes(path, eps, houses)
    out = tmp_path / "run"
    res = CliRunner().invoke(app, [str(a) for a in (
        "eval", "--episodes", path, "--agent", "imaginenav", "--imagination", "uniform", "--nvs", "warp",
        "--memory", "none", "--planner", "random", "--controller", "oracle", "--detector", "instance-oracle",
        "--size", SIZE, "--max-steps", "60", "--no-progress", "--maps", "0", "--out", out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert not (out / "errors.jsonl").read_text().strip()
    recs = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(recs) == 2 and all(PRIV_INSTANCE_DETECTOR in r["privileged"] for r in recs)
    s = json.loads((out / "summary.json").read_text())
    assert PRIV_INSTANCE_DETECTOR in s["privileged"]
    assert "instance-detector" in Path(out / "summary.md").read_text()
