"""The pair rule: exact filter counts, thresholds, the horizon at the episode end, splits, camera."""

import math

import numpy as np
import pytest

from imaginenav_data import camera
from imaginenav_data.pair_rule import PairOptions, mean_normalised_depth, select_pairs
from imaginenav_data.pairs import Reservoir, RunningStats, split_scenes

UP = math.pi / 2


def _straight(n, step=0.25):
    return np.array([(0.0, step * t, UP) for t in range(n)])


def test_mean_normalised_depth_is_habitats_convention():
    d = np.stack([
        np.full((4, 4), 0.5, np.float32),  # at the minimum -> 0
        np.full((4, 4), 5.0, np.float32),  # at the maximum -> 1
        np.full((4, 4), 100.0, np.float32),  # beyond is clipped -> 1
        np.full((4, 4), 0.0, np.float32),  # missing/zero depth clips to min -> 0
        np.array([[0.5, 5.0], [2.75, 2.75]], np.float32).repeat(2, 0).repeat(2, 1),  # mean of 0, 1, .5, .5
    ])
    np.testing.assert_allclose(mean_normalised_depth(d, (0.5, 5.0)), [0.0, 1.0, 1.0, 0.0, 0.5], atol=1e-7)


def test_exact_filter_counts_and_order():
    # n = 8 frames, T = 2: frames 6 and 7 have no target (horizon)
    yaw = np.radians([0, 0, 0, 60, 60, 60, 60, 60]) + UP
    pose = np.column_stack([np.zeros(8), 0.25 * np.arange(8), yaw])
    depth = np.full((8, 6, 6), 4.0, np.float32)
    depth[[0, 2, 4]] = 0.6  # low mean depth at frames 0, 2, 4
    cfg = PairOptions(horizon=2)
    sel = select_pairs(pose, depth, cfg)
    # dtheta(t) = yaw[t+2] - yaw[t]: 0, 60, 60, 0, 0, 0 for t = 0..5
    # frame 2 fails both depth and dtheta: counted once, as depth (depth is checked first)
    assert sel.counts == {"frames": 8, "dropped_horizon": 2, "dropped_depth": 3, "dropped_dtheta": 1,
                          "dropped_displacement": 0, "kept": 2}
    assert sel.frames.tolist() == [3, 5]
    # at t = 3 and 5 the agent faces 60 degrees left of +y while the path goes along +y by 0.5 m:
    # seen from O_t the target is ahead by 0.5 cos 60 and to the RIGHT by 0.5 sin 60
    s60 = 0.5 * math.sin(math.radians(60))
    np.testing.assert_allclose(sel.targets, [[s60, 0.25, 0], [s60, 0.25, 0]], atol=1e-12)
    c = sel.counts
    assert c["dropped_horizon"] + c["dropped_depth"] + c["dropped_dtheta"] + c["kept"] == c["frames"]


def test_thresholds_are_inclusive():
    # exactly 30 degrees (reached by float arithmetic) is kept; 30.01 is not
    n, T = 4, 1
    yaw = np.array([0.7, 0.7 + math.radians(30), 0.7 + math.radians(30) + math.radians(30.01), 0.0])
    pose = np.column_stack([np.zeros(n), np.zeros(n), yaw])
    depth = np.full((n, 2, 2), 3.0, np.float32)  # range (0, 10): exactly 0.3
    sel = select_pairs(pose, depth, PairOptions(horizon=T, depth_range=(0.0, 10.0), min_mean_depth=0.3))
    assert sel.frames.tolist() == [0]
    assert sel.counts["dropped_dtheta"] == 2  # 30.01 deg, and 0 - 60.01 deg
    assert sel.counts["dropped_depth"] == 0
    sel = select_pairs(pose, depth, PairOptions(horizon=T, depth_range=(0.0, 10.0), min_mean_depth=0.3001))
    assert sel.counts["dropped_depth"] == 3


def test_horizon_at_the_episode_end():
    for n in (0, 1, 5, 11, 12, 30):
        sel = select_pairs(_straight(n), np.full((n, 2, 2), 4.0, np.float32), PairOptions())  # T = 11
        assert sel.counts["dropped_horizon"] == min(n, 11)
        assert sel.counts["kept"] == max(n - 11, 0)
        if n > 11:
            assert sel.frames.max() + 11 == n - 1  # the last pair targets the last frame
            np.testing.assert_allclose(sel.targets[:, 1], 11 * 0.25)


def test_depth_of_the_tail_is_never_looked_at():
    n = 14
    depth = np.full((n, 2, 2), 4.0, np.float32)
    depth[n - 11:] = np.nan  # frames without a target may hold anything
    sel = select_pairs(_straight(n), depth, PairOptions())
    assert sel.counts["kept"] == 3


def test_targets_in_the_frame_of_o_t():
    # the agent turns left 90 degrees on the spot (to face -x), then walks 1 m: it ends at (-1, 0),
    # on the LEFT of where it started (dx = -1, dy = 0) and turned left (dtheta = +90 degrees)
    pose = np.array([(0, 0, UP), (0, 0, UP + math.pi / 4), (0, 0, math.pi), (-0.5, 0, math.pi), (-1, 0, math.pi)])
    sel = select_pairs(pose, np.full((5, 2, 2), 4.0, np.float32), PairOptions(horizon=4, max_dtheta_deg=180))
    np.testing.assert_allclose(sel.targets[0], (-1.0, 0.0, math.pi / 2), atol=1e-12)


def test_split_by_scene_is_deterministic_and_disjoint():
    scenes = [f"s{i}" for i in range(10)] * 3
    tr, va = split_scenes(scenes, 0.2, seed=0)
    assert len(va) == 2 and len(tr) == 8 and not set(tr) & set(va)
    assert (tr, va) == split_scenes(list(reversed(scenes)), 0.2, seed=0)  # order of input doesn't matter
    others = {tuple(split_scenes(scenes, 0.2, seed=s)[1]) for s in range(10)}
    assert len(others) > 1  # the seed matters
    assert split_scenes(["a", "b"], 0.01, 0)[1] != []  # at least one val scene when asked
    assert split_scenes(["a", "b"], 0.9, 0)[0] != []  # never all scenes in val
    assert split_scenes(["a"], 0.5, 0) == (["a"], [])  # one scene cannot be split
    assert split_scenes(scenes, 0.0, 0)[1] == []


def test_running_stats_and_reservoir():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1000, 3)) * [1, 2, 3] + [4, 5, 6]
    st = RunningStats()
    for chunk in np.array_split(x, 17):
        st.add(chunk)
    s = st.summary(("dx", "dy", "dtheta"))
    np.testing.assert_allclose(s["mean"], x.mean(0))
    np.testing.assert_allclose(s["std"], x.std(0))
    assert s["count"] == 1000
    a, b = Reservoir(5, 3), Reservoir(5, 3)
    for r in (a, b):
        for start in range(0, 100, 10):
            r.offer(10, lambda i, s=start: s + i)
    assert a.items == b.items and len(a.items) == 5 and a.seen == 100


def test_camera_projection():
    w = h = 128
    fx, fy = camera.focal_lengths(w, h)
    assert fx == pytest.approx(64 / math.tan(math.radians(39.5)))
    # a point straight ahead projects to the centre column, below the horizon
    u, v, front = camera.project_ground_point(0.0, 2.0, w, h)
    assert front and u == pytest.approx(64) and v == pytest.approx(64 + fy * 0.88 / 2.0)
    # to the right: u grows
    u2, _, _ = camera.project_ground_point(0.5, 2.0, w, h)
    assert u2 > 64
    # on the HFOV edge: dx / dy = tan(39.5 deg) -> u = w
    u3, _, _ = camera.project_ground_point(math.tan(math.radians(39.5)) * 3, 3.0, w, h)
    assert u3 == pytest.approx(w)
    # behind: not in front
    assert camera.project_ground_point(0.0, -1.0, w, h)[2] is False
    # an anisotropic resize keeps the source's square pixels
    fx_r, fy_r = camera.focal_lengths(128, 96, src_size=(640, 480))  # same aspect: square pixels stay square
    assert fy_r == pytest.approx(fx_r) and fx_r == pytest.approx(fx)
    fx_s, fy_s = camera.focal_lengths(128, 128, src_size=(640, 480))  # 4:3 squeezed into a square
    assert fy_s == pytest.approx(fx_s * 4 / 3)
    tu, tv, du, dv = camera.border_arrow(0.0, -1.0, w, h)
    assert dv > 0 and tv == pytest.approx(h - 4)  # behind: arrow at the bottom border, pointing down


def test_look_around_wraps_and_min_displacement_drops_it():
    """Eleven 30-degree left turns on the spot (330 degrees) wrap to dtheta = -30 and pass the
    |dtheta| filter with zero displacement; --min-displacement drops them, counted on their own."""
    turns = [UP + math.radians(30 * k) for k in range(12)]  # frames 0..11: the look-around
    walk = [turns[-1]] * 12  # then 12 frames walking straight ahead
    yaw = np.array(turns + walk)
    x = np.zeros(24)
    y = np.concatenate([np.zeros(12), 0.25 * np.arange(1, 13)])
    f = np.array([math.cos(turns[-1]), math.sin(turns[-1])])
    pose = np.column_stack([x + (y * f[0]), y * f[1], yaw])  # walk along the final heading
    depth = np.full((24, 2, 2), 4.0, np.float32)
    sel = select_pairs(pose, depth, PairOptions())  # T = 11, displacement filter off
    # t = 0: frames 0 -> 11 turned 330 degrees, wrapped to -30: kept, zero displacement;
    # t = 1..9 end facing 330 - 30 t (wrapped -60 ... -300 -> +60): dropped by |dtheta|;
    # t = 10 (+30), 11, 12 (0): kept, having walked
    assert sel.frames.tolist() == [0, 10, 11, 12] and sel.counts["dropped_dtheta"] == 9
    np.testing.assert_allclose(sel.targets[0], [0.0, 0.0, -math.radians(30)], atol=1e-12)
    stay = np.hypot(sel.targets[:, 0], sel.targets[:, 1]) < 1e-9
    assert stay.sum() == 1
    sel2 = select_pairs(pose, depth, PairOptions(min_displacement_m=0.05))
    assert sel2.counts == {**sel.counts, "dropped_displacement": 1, "kept": 3}
    assert 0 not in sel2.frames.tolist()
    # the displacement filter comes after |dtheta|: a pair dropped by both counts as dtheta
    sel3 = select_pairs(pose, depth, PairOptions(min_displacement_m=0.05, max_dtheta_deg=20))
    assert sel3.counts["dropped_dtheta"] >= 1 and sel3.counts["dropped_displacement"] == 0
    c = sel3.counts
    assert c["dropped_horizon"] + c["dropped_depth"] + c["dropped_dtheta"] + c["dropped_displacement"] + c["kept"] == 24
    # inclusive threshold: exactly 0.25 m kept at 0.25
    one = np.array([(0.0, 0.0, UP), (0.0, 0.25, UP)])
    sel = select_pairs(one, np.full((2, 2, 2), 4.0, np.float32), PairOptions(horizon=1, min_displacement_m=0.25))
    assert sel.counts["kept"] == 1


def test_examples_are_drawn_with_each_frames_pitch(tmp_path, monkeypatch):
    from imaginenav_data import plots

    seen = []
    real = camera.project_ground_point

    def spy(*a, **kw):
        seen.append((kw["pitch_deg"], kw["hfov_deg"], kw["camera_height"]))
        return real(*a, **kw)

    monkeypatch.setattr(camera, "project_ground_point", spy)
    img = np.zeros((8, 8, 3), np.uint8)
    exs = [{"rgb": img, "target": (0.0, 1.0, 0.0), "src_size": (8, 8), "label": "a"},
           {"rgb": img, "target": (0.0, 1.0, 0.0), "src_size": (8, 8), "label": "b", "pitch_deg": -30.0}]
    plots.plot_examples(exs, tmp_path / "ex.png", hfov_deg=90.0, camera_height=1.2)
    assert seen == [(0.0, 90.0, 1.2), (-30.0, 90.0, 1.2)]
    assert (tmp_path / "ex.png").stat().st_size > 0
