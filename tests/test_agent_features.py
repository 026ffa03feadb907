"""The Where2Imagine features the agent computes faster (channels-last layout, one batch for the memory's
frames and the imagined views) are the same to the bit as before, and so is everything the agent does."""

import copy

import numpy as np
import pytest
import torch
from test_agent_loop import run

from imaginenav_eval.agent.agent import build_imaginenav
from imaginenav_eval.agent.types import AgentOptions
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_train.inference import Where2ImaginePredictor, to_tensor
from imaginenav_train.models import backbone_features, build_where2imagine

SIZE = 64


@pytest.fixture(scope="module")
def nets():
    """A fresh ResNet-18 (the same computation as a trained one), its NCHW twin (the previous layout),
    and a predictor whose waypoints lie ~1.5 m ahead (so the planner has options to compare)."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = build_where2imagine({})
    ref = copy.deepcopy(model).eval()
    pred = Where2ImaginePredictor(model, {"input_size": SIZE, "target_mean": [0.0, 1.5, 0.0],
                                          "target_std": [0.3, 0.3, 0.2]})
    return pred, ref


def _images(n, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (n, SIZE, SIZE, 3), dtype=np.uint8)


def test_channels_last_gives_the_previous_features_to_the_bit(nets):
    pred, ref = nets
    imgs = _images(40)
    with torch.inference_mode():
        for n in (1, 2, 6, 14, 40):
            before = backbone_features(ref, to_tensor(imgs[:n])).numpy()  # the NCHW model, as before
            assert np.array_equal(pred.embed(imgs[:n]), before), n


def test_batches_of_two_or_more_agree_to_the_bit_and_a_batch_of_one_is_run_alone(nets):
    """The property prefetching rests on: an image's features are the same in every batch of two or more,
    wherever it sits (not in a batch of one: another kernel); and a prefetched call returns exactly what
    the call computes without it, the lone-image case included."""
    pred, _ = nets
    imgs = _images(12, seed=1)
    whole = pred.embed(imgs)
    assert np.array_equal(pred.embed(imgs[[5, 2]]), whole[[5, 2]])
    assert np.array_equal(pred.embed(imgs[[7, 3, 11, 0, 9]]), whole[[7, 3, 11, 0, 9]])

    plain = Where2ImaginePredictor(pred.model, pred.config)
    fast = Where2ImaginePredictor(pred.model, pred.config)
    for p in (plain, fast):
        p.enable_cache()
    assert fast.prefetch(imgs[:10]) == 10 and fast.prefetch(imgs[:10]) == 0  # known images: nothing runs
    calls = [imgs[[0]],  # a lone new image: run alone, the prefetched feature is not used
             imgs[[1, 2, 0]],  # two new (prefetched), one cached
             imgs[[3, 10, 10]],  # one prefetched, one not (twice): the missing one in a batch of two
             imgs[[11, 4]],  # one not prefetched, one prefetched
             imgs[[5, 6, 7, 8, 9]]]
    for c in calls:
        assert np.array_equal(fast.embed(c), plain.embed(c))
        assert np.array_equal(fast.predict(c), plain.predict(c))
    assert fast.prefetch_used == 9 and fast.cache_misses == plain.cache_misses
    fast.clear_cache()
    assert not fast._prefetched and fast.prefetch(imgs[:1]) == 0  # one image: never prefetched alone


def _run(env, agent, ep):
    return run(env, agent, ep, seed=7)  # the runner's way (tests/test_agent_loop.py)


@pytest.mark.parametrize("nvs", ["oracle", "warp"])
def test_agent_with_prefetch_matches_the_agent_without(nets, nvs):
    """The agent batching the memory's frames with the imagined views gives the same actions, cycles,
    keyframes, planner scores and memory embeddings (to the bit) as the agent embedding them in turn."""
    pred, _ = nets
    house = generate_house(31)
    ep = generate_episodes(house, 1, seed=3, task="objectnav")[0]
    env = NavEnv(width=SIZE, height=SIZE, max_steps=60)
    env.load_house(house)
    spec = AgentOptions(imagination="where2imagine", nvs=nvs, memory="global", planner="offline",
                        controller="geometric", memory_encoder="w2i")
    try:
        runs = []
        for prefetch in (True, False):
            p = Where2ImaginePredictor(pred.model, pred.config)
            agent = build_imaginenav(spec, predictor=p)
            if not prefetch:
                agent._prefetch = lambda offered: None  # the previous code's order: frames, then views
            runs.append((_run(env, agent, ep), agent, p))
        (fast, fast_agent, fp), (slow, slow_agent, sp) = runs
        assert fp.prefetch_used > 0 and sp.prefetch_used == 0  # the batched path did run
        assert fast[0] == slow[0]
        for info in (fast[1], slow[1]):
            for c in info["trace"]["cycles"]:
                c.pop("latency_s")  # the planner's latency: timing, not a result
        assert fast[1]["trace"] == slow[1]["trace"] and fast[1]["planning_cycles"] >= 3
        assert fast[2] == slow[2]
        assert [r["scores"] for r in fast_agent.planner.log] == [r["scores"] for r in slow_agent.planner.log]
        assert np.array_equal(np.stack(fast_agent.memory._emb), np.stack(slow_agent.memory._emb))
    finally:
        env.close()
