"""The per-frame result cache (agent/frame_cache.py): LRU behaviour, keys, and that the detectors that use it
give exactly what a fresh computation gives."""

import math

import numpy as np
import pytest

from imaginenav_data.poses import compose_pose
from imaginenav_eval.agent.detector import SiftDetector
from imaginenav_eval.agent.frame_cache import FrameCache, frame_key
from imaginenav_eval.agent.perception import as_perception
from imaginenav_eval.agent.types import Goal, Intrinsics
from imaginenav_eval.sim.objects import CATEGORY_INDEX, PERCEPTION_CLASSES


def test_lru_keeps_the_last_distinct_frames_and_counts_hits():
    c = FrameCache(2)
    calls = []

    def f(v):
        return lambda: calls.append(v) or v

    assert c.get(b"a", f(1)) == 1 and c.get(b"b", f(2)) == 2
    assert c.get(b"a", f(99)) == 1  # kept: not recomputed
    assert c.get(b"c", f(3)) == 3  # evicts b, the least recently used
    assert c.get(b"b", f(4)) == 4 and c.get(b"a", f(98)) == 98  # b was gone; then a (evicted by b)
    assert calls == [1, 2, 3, 4, 98] and (c.hits, c.misses) == (1, 5) and len(c) == 2
    off = FrameCache(0)
    assert off.get(b"a", f(5)) == 5 and off.get(b"a", f(6)) == 6 and len(off) == 0 and off.hits == 0
    assert FrameCache(1).get(b"n", lambda: None) is None  # None is a result like any other
    for bad in (-1, 1.5):
        with pytest.raises(ValueError):
            FrameCache(bad)
        with pytest.raises(ValueError):
            FrameCache(4, max_bytes=bad)


def test_the_cache_keeps_within_its_byte_budget():
    c = FrameCache(10, max_bytes=3000)
    for k in range(5):  # 1,000 bytes each: the oldest go once three are kept
        c.get(bytes([k]), lambda: (np.zeros(125), None))
    assert len(c) == 3 and c.bytes == 3000
    assert c.get(bytes([0]), lambda: "recomputed") == "recomputed"  # evicted
    big = c.get(b"big", lambda: [np.zeros(500), {"x": np.zeros(10)}])  # over the budget alone: not kept
    assert len(big) == 2 and b"big" not in c._d and c.bytes <= 3000
    c.clear()
    assert len(c) == 0 and c.bytes == 0


def test_keys_tell_bytes_shapes_dtypes_and_extras_apart():
    a = np.zeros((4, 4, 3), np.uint8)
    b = a.copy()
    b[1, 2, 0] = 1
    keys = {frame_key(a), frame_key(b), frame_key(a.reshape(4, 12, 1)), frame_key(a.astype(np.int16)),
            frame_key(a, None), frame_key(a, extra=(True,)), frame_key(a, a[..., 0])}
    assert len(keys) == 7
    assert frame_key(a) == frame_key(a.copy()) == frame_key(np.asfortranarray(a))  # the values, not the buffer


@pytest.fixture(scope="module")
def insinav_frames():
    """An InsINav goal image and frames near its pose, each twice, interleaved as a looping agent sees them."""
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    env = NavEnv()
    try:
        ep = generate_episodes(generate_house(3), 2, seed=0, task="insinav")[1]
        obs = env.reset(ep)
        frames = []
        for rel in ([0.1, -0.3, math.radians(10)], [-0.1, -0.2, math.radians(-12)], [0.0, -1.5, math.radians(60)]):
            v = env.render_at(compose_pose(ep.goal_image_pose, rel), outputs=("rgb", "depth"))
            frames.append({"rgb": v["rgb"], "depth": v["depth"]})
        goal = Goal("insinav", ep.object_category, CATEGORY_INDEX[ep.object_category], image=obs["instance_imagegoal"])
        return goal, frames + frames[::-1]
    finally:
        env.close()


def _same(d1, d2):
    if d1 is None or d2 is None:
        return d1 is d2
    return d1.pixels == d2.pixels and np.array_equal(d1.position, d2.position) and d1.score == d2.score


def test_sift_reuses_features_of_frames_seen_before_and_detects_the_same(insinav_frames):
    goal, frames = insinav_frames
    cached, fresh = SiftDetector(), SiftDetector()
    fresh.frames = FrameCache(0)
    intr = Intrinsics()
    dets = []
    for f in frames:
        a = cached.detect(f, goal, [0, 0, 0], intr)
        b = fresh.detect(f, goal, [0, 0, 0], intr)
        assert _same(a, b) and cached.last == fresh.last
        dets.append(a)
    assert any(d is not None for d in dets)  # the comparison covers detections, not only misses
    assert (cached.frames.hits, cached.frames.misses) == (3, 3) and fresh.frames.misses == 6
    # a changed frame is not mistaken for the one seen before
    f = dict(frames[0], rgb=frames[0]["rgb"].copy())
    f["rgb"][0, 0] ^= 1
    cached.detect(f, goal, [0, 0, 0], intr)
    assert cached.frames.misses == 4


class Runner:
    """A segmenter stand-in: labels from the frame's values, so other frames give other labels."""

    uses_depth = True
    classes = list(PERCEPTION_CLASSES)

    def __init__(self):
        self.passes = 0

    def predict(self, rgb, depth=None):
        self.passes += 1
        lab = (np.asarray(rgb)[..., 0].astype(np.int64) + (np.asarray(depth) > 1)) % len(PERCEPTION_CLASSES)
        return lab, np.full(lab.shape, 0.5, np.float32)


def test_segmenter_labels_of_a_frame_seen_before_are_reused_and_read_only():
    runner = Runner()
    p = as_perception(runner)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    depth = np.full((8, 8), 2.0, np.float32)
    lab1, conf1 = p.segment(rgb, depth)
    lab2, conf2 = p.segment(rgb.copy(), depth.copy())
    assert runner.passes == 1 and np.array_equal(lab1, lab2) and np.array_equal(conf1, conf2)
    with pytest.raises(ValueError):
        lab2[0, 0] = 3  # handed out twice: nobody may change it
    lab3, _ = p.segment(rgb, np.full((8, 8), 0.5, np.float32))  # the same RGB, other depth: computed
    assert runner.passes == 2 and not np.array_equal(lab1, lab3)
    p.segment(np.stack([rgb, rgb]), np.stack([depth, depth]), use="cycle")  # batches are not cached
    p.segment(np.stack([rgb, rgb]), np.stack([depth, depth]), use="cycle")
    assert runner.passes == 4
    s = p.stats()
    assert (s["step_calls"], s["step_images"], s["step_cached"], s["cycle_cached"]) == (3, 3, 1, 0)
