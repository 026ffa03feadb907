"""Rendering through the environment: determinism across regenerated houses, panorama = render_at."""

import math

import numpy as np

from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_eval.sim.renderer import Renderer


def test_same_seed_gives_bit_identical_frames_from_independent_houses():
    a, b = generate_house(11), generate_house(11)
    rng = np.random.default_rng(0)
    poses = [(*a.navgrid.sample_navigable(rng, 1)[0], rng.uniform(-math.pi, math.pi)) for _ in range(5)]
    with Renderer(a.mesh, width=64, height=64) as ra, Renderer(b.mesh, width=64, height=64) as rb:
        for x, y, yaw in poses:
            fa, fb = ra.render(x, y, yaw, pitch=0.3), rb.render(x, y, yaw, pitch=0.3)
            for k in ("rgb", "depth", "semantic", "instance"):
                assert np.array_equal(fa[k], fb[k]), k


def test_env_panorama_view_i_equals_render_at_heading_plus_60_i():
    env = NavEnv(width=64, height=64)
    h = generate_house(2)
    ep = generate_episodes(h, 1, seed=0, task="objectnav")[0]
    env.reset(ep)
    pano = env.panorama()
    x, y, yaw = env.pose
    for i in range(6):
        single = env.render_at((x, y, yaw + i * math.pi / 3))
        for k in ("rgb", "depth", "semantic"):
            assert np.array_equal(pano[k][i], single[k]), (i, k)
    env.close()


def test_observations_and_goal_image():
    env = NavEnv(width=64, height=64)
    h = generate_house(0)
    ep = next(e for e in generate_episodes(h, 3, seed=0, task="insinav"))
    obs = env.reset(ep)
    assert obs["rgb"].shape == (64, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].dtype == np.float32 and 0.5 <= obs["depth"].min() and obs["depth"].max() <= 5.0
    assert obs["semantic"].dtype == np.int32
    goal = obs["instance_imagegoal"]
    assert goal.shape == (64, 64, 3)
    # the goal image shows the goal instance
    inst = env.render_at(ep.goal_image_pose, outputs=("semantic",))["instance"]
    assert (inst == ep.goal_object_id).mean() > 0.02
    env.close()
