"""Detector: semantic min-pixels, instance oracle, SIFT on an InsINav episode, target positions."""

import math

import numpy as np
import pytest

from imaginenav_data.poses import compose_pose
from imaginenav_eval.agent.detector import make_detector, unproject_to_odom
from imaginenav_eval.agent.sim_bridge import floor_to_odom
from imaginenav_eval.agent.types import PRIV_INSTANCE_DETECTOR, PRIV_SEMANTIC_DETECTOR, Goal, Intrinsics
from imaginenav_eval.sim.objects import CATEGORY_INDEX

INTR = Intrinsics(width=32, height=32)


def test_semantic_min_pixels_and_position():
    det = make_detector("objectnav", min_pixels=20)
    assert det.name == "semantic" and det.privileged == [PRIV_SEMANTIC_DETECTOR]
    goal = Goal("objectnav", "chair", CATEGORY_INDEX["chair"])
    sem = np.zeros((32, 32), np.int32)
    depth = np.full((32, 32), 2.0, np.float32)
    sem[10:14, 14:18] = goal.category_index  # 16 pixels: too few
    obs = {"semantic": sem, "depth": depth}
    assert det.detect(obs, goal, [0, 0, math.pi / 2], INTR) is None
    sem[10:15, 14:18] = goal.category_index  # 20 pixels, centred on the optical axis, 2 m ahead
    d = det.detect(obs, goal, [1.0, 2.0, math.pi / 2], INTR)
    assert d is not None and d.pixels == 20
    assert np.allclose(d.position, [1.0, 4.0], atol=0.1) and d.distance == pytest.approx(2.0, abs=0.1)
    # beyond the far clip: seen but not measured, so no detection
    obs["depth"] = np.full((32, 32), 5.0, np.float32)
    assert det.detect(obs, goal, [0, 0, 0], INTR) is None
    # another category does not fire
    assert det.detect({"semantic": sem, "depth": depth}, Goal("objectnav", "bed", CATEGORY_INDEX["bed"]),
                      [0, 0, 0], INTR) is None


def test_unproject_with_pitch():
    # looking down 30 deg, the image centre at z-depth 1 lies 1 * cos(30 deg) ahead on the floor plane
    p = unproject_to_odom([15.5], [15.5], [1.0], [0.0, 0.0, math.pi / 2], INTR, pitch=-math.radians(30))
    assert np.allclose(p[0], [0.0, math.cos(math.radians(30))], atol=1e-6)
    p = unproject_to_odom([15], [31], [2.0], [0.0, 0.0, 0.0], INTR)  # right edge, facing +x
    assert p[0][0] == pytest.approx(2.0) and p[0][1] < -1.0


@pytest.fixture(scope="module")
def insinav():
    from imaginenav_eval.sim.env import NavEnv

    env = NavEnv()
    yield env
    env.close()


def _episode(env, k=0):
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    # houses 0 and 3: the second episode looks for a plant (chairs, thin and plain, match worse)
    return generate_episodes(generate_house(k), 2, seed=0, task="insinav")[1]


def test_sift_finds_the_goal_instance_and_not_elsewhere(insinav):
    env = insinav
    intr = Intrinsics()
    det = make_detector("insinav")
    assert det.name == "sift" and det.privileged == []
    hits = misses = fires = quiet = 0
    for k in (0, 3):
        ep = _episode(env, k)
        obs = env.reset(ep)
        goal = Goal("insinav", ep.object_category, CATEGORY_INDEX[ep.object_category],
                    image=obs["instance_imagegoal"], instance_id=ep.goal_object_id)
        # a view near the goal image's pose (stepped back and turned a little) shows the instance
        for rel in ([0.1, -0.3, math.radians(10)], [-0.1, -0.2, math.radians(-12)]):
            pose = compose_pose(ep.goal_image_pose, rel)
            v = env.render_at(pose, outputs=("rgb", "depth", "semantic", "instance"))
            assert (v["instance"] == ep.goal_object_id).mean() > 0.02
            agent = floor_to_odom(env.start_pose, pose)
            d = det.detect(v, goal, agent, intr)
            if d is None:
                misses += 1
                continue
            hits += 1
            # its position lies near the instance (the floor-plane median of the matched pixels)
            obj = env.house.object(ep.goal_object_id)
            centre = floor_to_odom(env.start_pose, [obj.center[0], obj.center[1], 0.0])[:2]
            half = 0.5 * math.hypot(obj.bbox[2] - obj.bbox[0], obj.bbox[3] - obj.bbox[1])
            assert np.hypot(*(d.position - centre)) < half + 0.5, (d.position, centre)
            assert d.pixels >= det.min_inliers
        # views of the start panorama that do not show the instance do not fire
        pano = env.panorama(outputs=("rgb", "depth", "instance"))
        for i in range(6):
            if (pano["instance"][i] == ep.goal_object_id).any():
                continue
            fired = det.detect({"rgb": pano["rgb"][i], "depth": pano["depth"][i]}, goal, [0, 0, 0], intr)
            fires += fired is not None
            quiet += fired is None
    assert hits >= 3 and fires == 0 and quiet >= 4, (hits, misses, fires, quiet)


def test_instance_oracle_and_options(insinav):
    env = insinav
    ep = _episode(env, 0)
    obs = env.reset(ep)
    goal = Goal("insinav", ep.object_category, CATEGORY_INDEX[ep.object_category],
                image=obs["instance_imagegoal"], instance_id=ep.goal_object_id)
    det = make_detector("insinav", "instance-oracle", min_pixels=30)
    assert det.privileged == [PRIV_INSTANCE_DETECTOR]
    v = env.render_at(ep.goal_image_pose, outputs=("rgb", "depth", "semantic", "instance"))
    d = det.detect(v, goal, floor_to_odom(env.start_pose, ep.goal_image_pose), Intrinsics())
    assert d is not None and d.pixels == int(((v["instance"] == ep.goal_object_id) & (v["depth"] < 5.0)).sum())
    other = Goal(goal.task, goal.category, goal.category_index, goal.image, instance_id=99999)
    assert det.detect(v, other, [0, 0, 0], Intrinsics()) is None
    with pytest.raises(ValueError):
        det.detect(v, Goal(goal.task, goal.category, goal.category_index, goal.image), [0, 0, 0], Intrinsics())
    for bad in (("objectnav", "sift"), ("objectnav", "instance-oracle"), ("pointnav", "auto"), ("insinav", "yolo")):
        with pytest.raises(ValueError):
            make_detector(*bad)
    with pytest.raises(ValueError):
        make_detector("insinav", "sift", ratio=1.5)
    assert make_detector("objectnav").name == "semantic"
