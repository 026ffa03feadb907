"""Imagination: where2imagine / uniform / none options and the depth pull-back."""

import math

import numpy as np
import pytest

from imaginenav_data.poses import compose_pose
from imaginenav_eval.agent.imagination import free_distance, make_imagination, obstacle_points, pull_back
from imaginenav_eval.agent.sim_bridge import odom_to_floor
from imaginenav_eval.agent.types import Intrinsics

INTR = Intrinsics(width=64, height=64)
START = np.array([0.0, 0.0, math.pi / 2])


def wall_panorama(wall_z=None, view=0, floor=True):
    """Synthetic z-depth panorama: the floor (from the pinhole model) below the horizon, the far clip
    above it, and optionally a wall filling view ``view`` at z-depth ``wall_z``."""
    h, w = INTR.height, INTR.width
    rows = (np.arange(h) + 0.5 - INTR.cy) / INTR.fy
    col = np.full(h, INTR.depth_range[1], np.float32)
    below = rows > 0
    if floor:
        col[below] = np.clip(INTR.camera_height / rows[below], *INTR.depth_range)
    d = np.repeat(np.tile(col[:, None], (1, w))[None], 6, 0).astype(np.float32)
    if wall_z is not None:
        d[view] = wall_z
    return {"rgb": np.zeros((6, h, w, 3), np.uint8), "depth": d}


def test_floor_and_far_clip_do_not_block():
    pano = wall_panorama()
    pts = obstacle_points(pano["depth"], INTR)
    assert len(pts) == 0  # floor rows excluded, far clip = "at least 5 m"
    rel, moved = pull_back([0.0, 7.0, 0.2], 0, pts)
    assert not moved and np.allclose(rel, [0.0, 7.0, 0.2])  # beyond the clip, still not pulled back


def test_wall_pulls_waypoint_back_by_the_agent_radius():
    pano = wall_panorama(wall_z=1.5, view=0)
    opts = make_imagination("uniform", distance=2.0).propose(pano, START, INTR)
    o = opts[0]
    assert o.pulled_back
    assert o.rel[1] == pytest.approx(1.5 - 0.18, abs=0.01) and o.rel[0] == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(o.raw_rel, [0, 2.0, 0])
    assert np.allclose(o.pose, [0.0, o.rel[1], math.pi / 2])  # straight ahead in the odometry frame
    # the opposite view is free
    assert not opts[3].pulled_back and np.allclose(opts[3].pose[:2], [0.0, -2.0], atol=1e-9)
    # the wall (79 deg wide) also clips the neighbouring views' rays where the disc would touch it
    for o in opts[1], opts[5]:
        assert o.pulled_back or np.hypot(*o.rel[:2]) * math.cos(math.radians(60)) <= 1.5


def test_near_clip_reading_is_a_surface_too_near_to_measure():
    pano = wall_panorama(wall_z=INTR.depth_range[0], view=0)  # view 0 reads the 0.5 m clip everywhere
    opts = make_imagination("uniform").propose(pano, START, INTR)
    # assumed at 0.3 m z-depth (not at 0.5 m: it may be nearer), so the waypoint stops 0.12 m ahead
    assert opts[0].pulled_back and opts[0].rel[1] == pytest.approx(0.3 - 0.18, abs=0.01)
    # 60 deg to the side of that wall the disc touches it after 0.24 m (0.3 - t cos 60 = 0.18)
    assert np.hypot(*opts[1].rel[:2]) == pytest.approx(0.24, abs=0.02)
    assert not opts[3].pulled_back


def test_bearing_outside_its_own_view_is_measured_in_the_neighbouring_view():
    # a waypoint from view 0 at 60 deg right lies in view 5 (turned right by 60 deg)
    pano = wall_panorama(wall_z=1.0, view=5)
    pts = obstacle_points(pano["depth"], INTR)
    a = math.radians(60)
    rel, moved = pull_back([2.0 * math.sin(a), 2.0 * math.cos(a), 0.0], 0, pts)
    assert moved and np.hypot(rel[0], rel[1]) == pytest.approx(1.0 - 0.18, abs=0.02)
    # the same waypoint expressed in view 5's own frame gives the same answer
    rel5, moved5 = pull_back([0.0, 2.0, 0.0], 5, pts)
    assert moved5 and np.hypot(*rel5[:2]) == pytest.approx(np.hypot(*rel[:2]), abs=1e-6)


def test_dropped_depth_readings_are_no_obstacles():
    """A noisy sensor's dropped pixels read 0 (no measurement): unlike the near clip (0.5 m: "this near or
    nearer"), they put no obstacle next to the agent."""
    h, w = INTR.height, INTR.width
    depth = np.full((6, h, w), INTR.depth_range[1], np.float32)  # nothing in range
    assert len(obstacle_points(depth, INTR)) == 0
    depth[:, h // 2 - 4:h // 2 + 4, :] = 0.0  # dropped readings at obstacle height
    assert len(obstacle_points(depth, INTR)) == 0
    depth[:, h // 2 - 4:h // 2 + 4, :] = INTR.depth_range[0]  # the near clip is an obstacle
    pts = obstacle_points(depth, INTR)
    assert len(pts) > 0 and np.hypot(pts[:, 0], pts[:, 1]).max() < 0.5


def test_near_obstacle_at_the_side_of_the_corridor():
    # a 0.1 m thin post 0.1 m right of the ray at 1.2 m: the disc (r 0.18) touches it
    pts = np.array([[0.1, 1.2]], np.float32)
    s = free_distance(pts, 0.0, 0.18)
    assert s == pytest.approx(1.2 - math.sqrt(0.18 ** 2 - 0.1 ** 2), abs=1e-6)
    assert free_distance(np.array([[0.25, 1.2]], np.float32), 0.0, 0.18) == math.inf


class FakePredictor:
    def __init__(self, out):
        self.out = np.asarray(out, np.float32)
        self.calls = []

    def predict(self, rgb):
        self.calls.append(rgb.shape)
        return self.out


def test_where2imagine_composes_view_headings_in_one_batch():
    pano = wall_panorama()
    out = np.tile([[0.5, 1.5, 0.3]], (6, 1))
    pred = FakePredictor(out)
    opts = make_imagination("where2imagine", predictor=pred).propose(pano, [1.0, 2.0, 0.4], INTR)
    assert pred.calls == [(6, 64, 64, 3)]
    for i, o in enumerate(opts):
        assert not o.pulled_back
        expect = compose_pose([1.0, 2.0, 0.4 + math.radians(60) * i], out[i])
        assert np.allclose(o.pose, expect, atol=1e-6)
    with pytest.raises(ValueError):
        make_imagination("where2imagine")
    with pytest.raises(ValueError):
        make_imagination("where2imagine", predictor=FakePredictor(np.zeros((5, 3)))).propose(pano, START, INTR)
    with pytest.raises(ValueError):
        make_imagination("nope")


def test_fresh_real_where2imagine_predictor():
    """A freshly initialised Where2Imagine ResNet-18 (no checkpoint) through the real predictor."""
    torch = pytest.importorskip("torch")
    from imaginenav_train.inference import Where2ImaginePredictor
    from imaginenav_train.models import build_where2imagine

    torch.manual_seed(0)
    pred = Where2ImaginePredictor(build_where2imagine({}), {"input_size": 64, "target_mean": (0.0, 1.5, 0.0),
                                                            "target_std": (0.3, 0.5, 0.2)})
    pano = wall_panorama(wall_z=1.0, view=1)
    pano["rgb"] = np.random.default_rng(0).integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
    raw = pred.predict(pano["rgb"])
    opts = make_imagination("where2imagine", predictor=pred).propose(pano, START, INTR)
    assert len(opts) == 6 and all(np.isfinite(o.pose).all() for o in opts)
    for i, o in enumerate(opts):
        assert np.allclose(o.raw_rel, raw[i])
        if not o.pulled_back:
            assert np.allclose(o.pose, compose_pose([0.0, 0.0, math.pi / 2 + math.radians(60) * i], raw[i]))


def test_none_copies_current_views():
    pano = wall_panorama(wall_z=1.0, view=2)
    pano["rgb"][:] = np.arange(6, dtype=np.uint8)[:, None, None, None]
    opts = make_imagination("none").propose(pano, START, INTR)
    for i, o in enumerate(opts):
        assert (o.rgb == i).all() and np.array_equal(o.depth, pano["depth"][i])
    assert opts[2].pulled_back and opts[2].rel[1] == pytest.approx(1.0 - 0.18, abs=0.01)  # pulled back the same way
    assert not opts[0].pulled_back and opts[0].rel[1] == 2.0


def test_pull_back_in_the_simulator_matches_the_free_distance(env_episode):
    """Against the simulator's (privileged) grid inflated by the agent radius, which the agent never
    reads: the pulled-back distance along each view's ray matches the grid's straight-line free
    distance to a grid cell or two on most rays (the rest: obstacles nearer than the 0.5 m near
    clip or in the camera's blind zone below the image)."""
    env, eps = env_episode
    intr = Intrinsics(width=env.config.width, height=env.config.height)
    im = make_imagination("uniform", distance=3.0)
    err, raw_err = [], []
    ts = np.arange(0.0, 3.0001, 0.02)
    for ep in eps:
        env.reset(ep)
        pano = env.panorama(outputs=("rgb", "depth"))
        g = env.house.navgrid
        x0, y0, yaw = env.pose
        for o in im.propose(pano, START, intr):
            a = yaw + math.radians(60) * o.index
            ok = [g.segment_free(x0, y0, x0 + t * math.cos(a), y0 + t * math.sin(a)) for t in ts]
            true = 3.0 if all(ok) else ts[max(0, int(np.argmin(ok)) - 1)]
            err.append(abs(math.hypot(*o.rel[:2]) - true))
            raw_err.append(3.0 - true)
            # the option's pose is in the odometry frame: back in the floor frame it lies on the ray
            f = odom_to_floor(env.start_pose, o.pose)
            assert math.hypot(f[0] - x0 - math.hypot(*o.rel[:2]) * math.cos(a),
                              f[1] - y0 - math.hypot(*o.rel[:2]) * math.sin(a)) < 1e-6
    err = np.array(err)
    assert np.median(err) <= 0.06, np.sort(err)
    assert (err <= 0.15).mean() >= 0.75 and np.quantile(err, 0.9) <= 0.4, np.sort(err)
    assert np.median(raw_err) > 1.0  # the test is not vacuous: most rays do hit something


@pytest.fixture(scope="module")
def env_episode():
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    env = NavEnv(width=96, height=96)
    eps = generate_episodes(generate_house(0), 4, seed=1) + generate_episodes(generate_house(1), 4, seed=2)
    yield env, eps
    env.close()


def test_controls_train_mean_and_uniform_at_the_predicted_distance():
    """The Where2Imagine controls: ``train-mean`` gives every view the run's train-mean waypoint without running
    the model; ``uniform-w2i`` walks the checkpoint's mean predicted distance straight along each view."""
    from imaginenav_data.errors import UserError

    pano = wall_panorama()
    pred = FakePredictor(np.zeros((6, 3)))
    pred.target_mean = np.array([0.1, 1.4, -0.05])
    pred.config = {"val": {"val_pred_distance_m": 1.7}, "data": "pairs"}
    opts = make_imagination("train-mean", predictor=pred).propose(pano, START, INTR)
    assert pred.calls == []  # the image is never looked at
    for i, o in enumerate(opts):
        assert np.allclose(o.raw_rel, pred.target_mean) and not o.pulled_back
        assert np.allclose(o.pose, compose_pose([0.0, 0.0, math.pi / 2 + math.radians(60) * i], pred.target_mean))
    opts = make_imagination("uniform-w2i", predictor=pred).propose(pano, START, INTR)
    assert pred.calls == [] and all(np.allclose(o.raw_rel, [0.0, 1.7, 0.0]) for o in opts)
    pred.config = {"val": {"val_mse": 0.5}, "data": "pairs"}  # a checkpoint from before the distance was recorded
    with pytest.raises(UserError, match="val_pred_distance_m"):
        make_imagination("uniform-w2i", predictor=pred)
    with pytest.raises(ValueError):
        make_imagination("train-mean")
