"""The ImagineNav++ loop end to end: ObjectNav and InsINav episodes with every component option."""

import dataclasses
import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pytest

from imaginenav_eval.agent.agent import build_imaginenav
from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors, episode_inputs
from imaginenav_eval.agent.types import (
    PRIV_GOAL_CATEGORY,
    PRIV_OFFLINE_PLANNER,
    PRIV_ORACLE_CONTROLLER,
    PRIV_ORACLE_NVS,
    PRIV_SEMANTIC_DETECTOR,
    AgentOptions,
    Goal,
)
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_eval.sim.objects import CATEGORY_INDEX

SIZE = 64


@pytest.fixture(scope="module")
def world():
    house = generate_house(31)  # 4 rooms
    eps = {"objectnav": generate_episodes(house, 2, seed=1, task="objectnav"),
           "insinav": generate_episodes(house, 1, seed=1, task="insinav")}
    env = NavEnv(width=SIZE, height=SIZE, max_steps=24)
    env.load_house(house)
    yield house, eps, env
    env.close()


@pytest.fixture(scope="module")
def vlm_server():
    """A loopback OpenAI-compatible endpoint that always answers option 2 (in a code fence)."""
    calls = []

    class H(BaseHTTPRequestHandler):
        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            calls.append(body)
            text = '```json\n{"Reason": "the hallway looks open", "Choice": 2}\n```'
            out = json.dumps({"id": "x", "object": "chat.completion", "model": body.get("model"),
                              "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                                           "finish_reason": "stop"}],
                              "usage": {"prompt_tokens": 100, "completion_tokens": 20}}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(out)))
            self.end_headers()
            self.wfile.write(out)

        def log_message(self, *a):
            pass

    srv = HTTPServer(("127.0.0.1", 0), H)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_port}/v1", calls
    srv.shutdown()


def run(env, agent, ep, seed: int | None = None):
    """The runner's way: the agent sees only what its components declare (episode_inputs); ``seed``
    seeds the agent first."""
    obs = env.reset(ep)
    inputs = episode_inputs(env, agent, ep, obs)
    if seed is not None:
        agent.seed(seed)
    agent.reset(inputs.goal, inputs.sensors, inputs.handle)
    obs = inputs.observe(obs)
    actions, done = [], False
    while not done:
        a = agent.act(obs)
        actions.append(int(a))
        obs, _, done, _ = env.step(a)
        obs = inputs.observe(obs)
    return actions, agent.episode_info(), env.metrics()


# every option of every component (imagination, nvs, memory, planner, controller) runs; each nvs,
# planner and controller option once per task
CONFIGS = [
    ("objectnav", dict(imagination="where2imagine", nvs="warp", memory="global", planner="offline",
                       controller="geometric")),
    ("objectnav", dict(imagination="uniform", nvs="oracle", memory="incremental", planner="random",
                       controller="oracle")),
    ("objectnav", dict(imagination="none", nvs="none", memory="none", planner="vlm", controller="learned")),
    ("insinav", dict(imagination="uniform", nvs="none", memory="full", planner="offline", controller="oracle")),
    ("insinav", dict(imagination="where2imagine", nvs="warp", memory="uniform", planner="random",
                     controller="learned")),
    ("insinav", dict(imagination="none", nvs="oracle", memory="global", planner="vlm", controller="geometric")),
]


def expected_privileged(cfg, task):
    exp = set()
    if cfg["nvs"] == "oracle":
        exp.add(PRIV_ORACLE_NVS)
    if cfg["planner"] == "offline":
        exp.add(PRIV_OFFLINE_PLANNER)
        if task == "insinav":  # its semantic terms need the goal instance's category as text
            exp.add(PRIV_GOAL_CATEGORY)
    if cfg["controller"] == "oracle":
        exp.add(PRIV_ORACLE_CONTROLLER)
    if task == "objectnav":  # detector auto: semantic for ObjectNav, SIFT (not privileged) for InsINav
        exp.add(PRIV_SEMANTIC_DETECTOR)
    return exp


@pytest.mark.parametrize("memory", ["full", "global"])
def test_every_memory_gives_the_planner_its_embeddings(world, models, memory):
    """Full memory too: the planner's novelty term compares imagined views with the keyframes through
    the memory's encoder (the full row once ran without it, so it had fewer planner terms than the
    selective rows it is compared with)."""
    house, eps, env = world
    pred, _ = models
    spec = AgentOptions(imagination="uniform", nvs="oracle", memory=memory, planner="offline", controller="oracle",
                     memory_encoder="stats", cycle_steps=6)
    agent = build_imaginenav(spec, predictor=pred)
    assert agent.embed is not None
    run(env, agent, eps["objectnav"][0])
    kfs = agent.keyframes()
    assert kfs and all(k.embedding is not None for k in kfs)
    assert agent.episode_info()["components"]["memory_encoder"] is not None
    none = build_imaginenav(dataclasses.replace(spec, memory="none"), predictor=pred)
    assert none.embed is None


@pytest.mark.parametrize("k", range(len(CONFIGS)))
def test_episode_with_each_option(world, models, vlm_server, k):
    house, eps, env = world
    pred, runner = models
    task, cfg = CONFIGS[k]
    cfg = dict(cfg)
    url, calls = vlm_server
    spec = AgentOptions(**cfg, memory_encoder="stats", cycle_steps=6,
                     vlm={"base_url": url, "model": "test-vlm", "api_key_env": None, "timeout_s": 5, "retries": 0}
                     if cfg["planner"] == "vlm" else {})
    agent = build_imaginenav(spec, predictor=pred, pointnav=runner() if cfg["controller"] == "learned" else None)
    ep = eps[task][0]
    actions, info, m = run(env, agent, ep)
    assert 1 <= len(actions) <= 24 and all(0 <= a <= 3 for a in actions)
    assert set(info["privileged"]) == expected_privileged(cfg, task)
    comp = info["components"]
    for role in ("imagination", "nvs", "memory", "planner", "controller"):
        assert comp[role] == cfg[role], (role, comp)
    tr = info["trace"]
    assert len(tr["path"]) == len(actions)
    assert info["planning_cycles"] == len(tr["cycles"]) >= 1
    for c in tr["cycles"]:
        assert len(c["options"]) == 6
        assert c["choice"] in c["offered"] or (c["end"] == "no-option" and c["choice"] is None and not c["offered"])
        assert c["end"] in ("reached", "budget", "unreachable", "stuck", "interrupted", "no-option")
        assert c["steps"] <= spec.cycle_steps + 1
    if cfg["memory"] in ("global", "incremental", "uniform", "full"):
        assert info["keyframes"] >= 1 and all(kf["tier"] for kf in tr["keyframes"])
    else:
        assert info["keyframes"] == 0
    if cfg["planner"] == "vlm":
        assert calls and info["planner_calls"] >= 1 and not info["planner_fallbacks"]
        # "Choice": 2 is the second option shown (labels count from 1 over the offered options)
        assert all(c["choice"] == c["offered"][1] for c in tr["cycles"] if len(c["offered"]) >= 2)
        assert any(len(c["offered"]) >= 2 for c in tr["cycles"])
    if k not in (1, 2):
        return
    # the same spec and episode repeat exactly
    agent2 = build_imaginenav(spec, predictor=pred, pointnav=runner() if cfg["controller"] == "learned" else None)
    actions2, _, _ = run(env, agent2, ep)
    assert actions2 == actions


def test_agent_finds_the_target_and_stops(models):
    """A short ObjectNav episode: the agent sees the target, drives to it and STOPs in range."""
    house = generate_house(31)
    ep = generate_episodes(house, 1, seed=1, task="objectnav")[0]
    env = NavEnv(width=SIZE, height=SIZE, max_steps=150)
    env.load_house(house)
    agent = build_imaginenav(AgentOptions(imagination="uniform", nvs="none", memory="none", planner="offline",
                                  controller="geometric"))
    actions, info, m = run(env, agent, ep)
    env.close()
    assert actions[-1] == 0 and m["success"] == 1.0, (m, info["stop_reason"])
    assert info["stop_reason"].startswith(("detected", "reached")) and info["trace"]["detections"]


def test_missing_checkpoint_is_a_user_error():
    from imaginenav_data.errors import UserError

    with pytest.raises(UserError, match="--w2i"):
        build_imaginenav(AgentOptions(imagination="where2imagine", memory_encoder="stats"))
    with pytest.raises(UserError, match="--pointnav"):
        build_imaginenav(AgentOptions(imagination="uniform", memory_encoder="stats", controller="learned"))


def test_feature_cache_and_batched_memory_match_the_plain_path(world, models):
    """The agent's per-image feature cache and its batched memory embedding change the cost only: the
    same episode with the cache off and one embedding per step (the memory fed eagerly) gives the
    same actions and keyframes; the cache is hit (the current frame is panorama view 0) and it is
    cleared every episode."""
    from imaginenav_train.inference import Where2ImaginePredictor

    house, eps, env = world
    pred, _ = models
    spec = AgentOptions(imagination="where2imagine", nvs="warp", memory="global", planner="offline",
                     controller="geometric", memory_encoder="w2i")
    fast = build_imaginenav(spec, predictor=pred)
    assert fast._defer_memory and fast.feature_caches == [pred]
    ep = eps["objectnav"][0]
    a_fast, info_fast, _ = run(env, fast, ep)
    assert pred.cache_hits > 0 and pred.cache_misses > 0

    plain_pred = Where2ImaginePredictor(pred.model, pred.config)  # the same weights, no cache
    plain = build_imaginenav(spec, predictor=plain_pred)
    plain.feature_caches = []
    plain._defer_memory = False  # one forward pass per step, as before
    plain_pred._cache = None
    a_plain, info_plain, _ = run(env, plain, ep)
    assert a_fast == a_plain
    assert info_fast["trace"]["keyframes"] == info_plain["trace"]["keyframes"]
    assert info_fast["keyframes"] == info_plain["keyframes"]

    x = np.random.default_rng(0).integers(0, 255, (6, SIZE, SIZE, 3), dtype=np.uint8)
    np.testing.assert_allclose(pred.predict(x), plain_pred.predict(x), rtol=1e-4, atol=1e-5)
    n = len(pred._cache)
    fast.reset(Goal(task="objectnav", category=ep.object_category,
                    category_index=CATEGORY_INDEX[ep.object_category]), SimSensors(env), SimPrivileged(env))
    assert n > 0 and len(pred._cache) == 0
