"""Novel-view synthesis: warp (geometry, holes), oracle, none, plugins."""

import math

import numpy as np
import pytest

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.imagination import make_imagination
from imaginenav_eval.agent.nvs import HOLE_COLOR, PointCloud, make_nvs
from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors
from imaginenav_eval.agent.types import PRIV_ORACLE_NVS, Option

START = np.array([0.0, 0.0, math.pi / 2])


@pytest.fixture(scope="module")
def sim():
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    env = NavEnv(width=96, height=96)
    ep = generate_episodes(generate_house(0), 1, seed=3)[0]
    env.reset(ep)
    sensors, priv = SimSensors(env), SimPrivileged(env)
    yield env, sensors, priv, sensors.panorama()
    env.close()


def test_warp_reproduces_a_pure_rotation(sim):
    env, sensors, priv, pano = sim
    intr = sensors.intrinsics
    nvs = make_nvs("warp")
    assert nvs.privileged == []
    cloud = PointCloud(pano, intr)
    for deg in (30.0, -100.0, 150.0):  # between panorama views: every pixel was seen by one of them
        res = nvs.render(cloud, (0.0, 0.0, math.radians(deg)), intr)
        true = priv.render_odom([0.0, 0.0, math.pi / 2 + math.radians(deg)])
        seen = res["depth"] > 0
        # the far clip is on z-depth, so a point at a range >= 5 m may read the clip in every view
        # that saw it (unknown, not splatted); nearer points were measured by some view
        h, w = intr.height, intr.width
        tx = (np.arange(w) + 0.5 - intr.cx) / intr.fx
        ty = (np.arange(h) + 0.5 - intr.cy) / intr.fy
        rng = true["depth"] * np.sqrt(1 + tx[None, :] ** 2 + ty[:, None] ** 2)
        far = rng >= intr.depth_range[1] - 1e-3
        # holes only there, or in the top and bottom corners between two views, which no panorama
        # view covers (their vertical FOV is measured on their own axes)
        unseen = ~seen & ~far
        band = slice(intr.height // 5, intr.height - intr.height // 5)
        assert unseen[band].mean() < 0.002 and unseen.mean() < 0.03
        assert seen.mean() > 0.6
        assert (res["rgb"][~seen] == HOLE_COLOR).all() and (res["semantic"][~seen] == -1).all()
        err = np.abs(res["rgb"].astype(np.int16) - true["rgb"].astype(np.int16))[seen]
        assert np.median(err) <= 3 and err.mean() < 12
        assert np.median((np.abs(res["depth"] - true["depth"]) / true["depth"])[seen]) < 0.02  # a splat is 2x2 px
        assert (res["semantic"] == true["semantic"])[seen].mean() > 0.95
        assert (res["instance"] == true["instance"])[seen].mean() > 0.95
        assert res["hole_fraction"] == pytest.approx(1.0 - seen.mean())


def test_warp_leaves_holes_where_nothing_was_seen(sim):
    env, sensors, priv, pano = sim
    intr = sensors.intrinsics
    nvs = make_nvs("warp")
    # only view 0 was seen: a camera turned to look backwards sees nothing of it
    only0 = {k: v.copy() for k, v in pano.items()}
    only0["depth"][1:] = intr.depth_range[1]  # far clip = unknown
    back = nvs.render(PointCloud(only0, intr), (0.0, 0.0, math.pi), intr)
    assert back["hole_fraction"] == 1.0 and (back["depth"] == 0).all() and (back["instance"] == -1).all()
    # turned by 60 deg: the part that overlaps view 0 is filled, the rest is a hole
    side = nvs.render(PointCloud(only0, intr), (0.0, 0.0, math.radians(60)), intr)
    seen = side["depth"] > 0
    assert 0.05 < seen.mean() < 0.5
    assert seen[:, -5:].mean() > 0.5 and not seen[:, :intr.width // 2].any()  # view 0 lies to the right
    # stepping back from the wall: the frame's border (outside what the views saw) stays a hole
    o = Option(index=0, rel=np.zeros(3), pose=np.array([0.0, -1.5, math.pi / 2]))
    nvs.fill([o], only0, START, intr)
    assert o.hole_fraction > 0.05 and o.rgb.shape == (intr.height, intr.width, 3) and o.rgb.dtype == np.uint8


def test_warp_forward_motion_has_no_pinholes_on_surfaces(sim):
    env, sensors, priv, pano = sim
    intr = sensors.intrinsics
    opts = make_imagination("uniform").propose(pano, START, intr)
    make_nvs("warp").fill(opts, pano, START, intr)
    for o in opts:
        true = priv.render_odom(o.pose)
        seen = o.depth > 0
        near = true["depth"] < intr.depth_range[1] - 1e-4
        # holes on surfaces the true view sees: disocclusions only, not a splatting pattern
        assert (~seen & near).mean() < 0.35, o.index
        err = np.abs(o.rgb.astype(np.int16) - true["rgb"].astype(np.int16))[seen]
        assert np.median(err) <= 12, o.index


def floor_pose_by_hand(start, ahead, left, turn):
    """Where "``ahead`` m ahead, ``left`` m to the left, turned ``turn`` rad left" of a floor-frame
    start pose lies in the floor frame: plain trig, independent of the toolkit's frame maths."""
    sx, sy, yaw = start
    return np.array([sx + ahead * math.cos(yaw) - left * math.sin(yaw),
                     sy + ahead * math.sin(yaw) + left * math.cos(yaw), yaw + turn])


# (floor-frame start pose, metres ahead, metres left, turn left in rad) on free floor of house 0
ORACLE_CASES = [
    ((9.0, 2.5, 0.0), 1.0, 0.5, math.radians(30)),  # facing +x: ahead is +x, left is +y
    ((5.3, 2.3, 2.5), 0.8, -0.6, math.radians(-45)),  # an odd heading; 0.6 m right, turned right
]
OUTPUTS = ("rgb", "depth", "semantic", "instance")


def test_floor_pose_by_hand():
    assert np.allclose(floor_pose_by_hand((9.0, 2.5, 0.0), 1.0, 0.5, math.radians(30)),
                       (10.0, 3.0, math.radians(30)))
    assert np.allclose(floor_pose_by_hand((1.0, 2.0, math.pi / 2), 1.0, 0.5, 0.0), (0.5, 3.0, math.pi / 2))


@pytest.mark.parametrize("start_floor, ahead, left, turn", ORACLE_CASES, ids=["facing+x", "odd-heading"])
def test_oracle_renders_the_true_view_at_a_hand_worked_pose(sim, start_floor, ahead, left, turn):
    """The oracle's view of an odometry-frame option equals a direct render at the floor-frame pose
    worked out by hand, so a sign or frame error in the odometry -> floor conversion (left / right,
    the turn's sign, the start heading) fails here."""
    env, sensors, priv, _ = sim
    intr = sensors.intrinsics
    # the odometry frame (agent/types.py): start at (0, 0) facing +y, x to the start's right
    option_odom = np.array([-left, ahead, math.pi / 2 + turn])
    option_floor = floor_pose_by_hand(start_floor, ahead, left, turn)
    for p in (start_floor, option_floor):
        assert env.house.navgrid.is_navigable(p[0], p[1]), f"house 0 changed: {p[:2]} is not free floor any more"
    nvs = make_nvs("oracle")
    assert nvs.privileged == [PRIV_ORACLE_NVS]
    try:
        env.reset(env.episode, start_pose=np.array(start_floor))
        pano = sensors.panorama()
        opt = Option(index=0, rel=np.zeros(3), pose=option_odom)
        nvs.fill([opt], pano, START, intr, privileged=priv)
        true = env.render_at(option_floor, outputs=OUTPUTS)
        for k in OUTPUTS:
            assert np.array_equal(getattr(opt, k), true[k]), k
        assert opt.hole_fraction == 0.0
        # and the poses a frame error would give render other views here, so the check can fail
        for what, pose in (("left/right swapped", floor_pose_by_hand(start_floor, ahead, -left, turn)),
                           ("turn sign flipped", floor_pose_by_hand(start_floor, ahead, left, -turn))):
            other = env.render_at(pose, outputs=("rgb",))["rgb"]
            assert np.abs(other.astype(np.int16) - true["rgb"].astype(np.int16)).mean() > 10, what
        with pytest.raises(ValueError, match="privileged"):
            make_nvs("oracle").fill([Option(index=0, rel=np.zeros(3), pose=option_odom)], pano, START, intr)
    finally:
        env.reset(env.episode)


def test_none_and_prefilled_options_pass_through(sim):
    env, sensors, priv, pano = sim
    intr = sensors.intrinsics
    opts = make_imagination("uniform").propose(pano, START, intr)
    make_nvs("none").fill(opts, pano, START, intr)
    for o in opts:
        assert np.array_equal(o.rgb, pano["rgb"][o.index]) and np.array_equal(o.semantic, pano["semantic"][o.index])
    # imagination 'none' already carries the current views: warp leaves them alone
    cur = make_imagination("none").propose(pano, START, intr)
    make_nvs("warp").fill(cur, pano, START, intr)
    assert all(np.array_equal(o.rgb, pano["rgb"][o.index]) for o in cur)


PLUGIN = '''
"""A test NVS plugin (see docs/nvs.md): shifts the image by the lateral offset, records its calls."""

import numpy as np

CALLS = []


def shift(rgb, depth, rel_pose, intrinsics):
    CALLS.append((rgb.shape, rgb.dtype, depth.shape, depth.dtype, tuple(rel_pose), intrinsics.width))
    px = int(round(rel_pose[0] * 10))
    return np.roll(rgb, -px, axis=1)


def with_depth(rgb, depth, rel_pose, intrinsics):
    return {"rgb": rgb[::-1].copy(), "depth": depth[::-1].copy(), "hole_fraction": 0.25}


def bad_shape(rgb, depth, rel_pose, intrinsics):
    return rgb[:10]


NOT_CALLABLE = 3
'''


def test_plugin(sim, tmp_path, monkeypatch):
    import importlib

    (tmp_path / "nvs_plugin_example.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    plug = importlib.import_module("nvs_plugin_example")

    env, sensors, priv, pano = sim
    intr = sensors.intrinsics
    plug.CALLS.clear()
    nvs = make_nvs("nvs_plugin_example:shift")
    assert nvs.name == "nvs_plugin_example:shift" and nvs.privileged == []
    pred = np.tile([[0.3, 1.0, 0.1]], (6, 1))

    class P:
        def predict(self, rgb):
            return pred

    opts = make_imagination("where2imagine", predictor=P()).propose(pano, START, intr)
    nvs.fill(opts, pano, START, intr)
    assert len(plug.CALLS) == 6
    h, w = intr.height, intr.width
    for o, call in zip(opts, plug.CALLS):
        assert call[:4] == ((h, w, 3), np.uint8, (h, w), np.float32) and call[5] == w
        assert np.allclose(call[4], o.rel, atol=1e-9)  # relative to the option's own view
        assert np.array_equal(o.rgb, np.roll(pano["rgb"][o.index], -int(round(o.rel[0] * 10)), axis=1))
        assert o.depth is None and o.semantic is None
    opts = make_imagination("uniform").propose(pano, START, intr)
    make_nvs("nvs_plugin_example:with_depth").fill(opts, pano, START, intr)
    assert opts[0].hole_fraction == 0.25 and np.array_equal(opts[0].depth, pano["depth"][0][::-1])
    with pytest.raises(ValueError, match="uint8 RGB"):
        make_nvs("nvs_plugin_example:bad_shape").fill([Option(0, np.zeros(3), START.copy())], pano, START, intr)
    for bad in ("nvs_plugin_example:nope", "nvs_plugin_example:NOT_CALLABLE",
                "no_such_module_xyz:f", ":f", "warpp"):
        with pytest.raises(UserError, match="--nvs"):
            make_nvs(bad)
