"""Simulator noise (issue #20): each model against its definition on synthetic inputs, seeding, the
odometry modes, the oracle's odometry-to-floor mapping, a tiny eval under the preset, and bad input."""

import json
import math

import numpy as np
import pytest
from clitools import one_line_error, result_lines, run_cli

from imaginenav_data.poses import compose_pose, relative_pose, wrap_angle
from imaginenav_data.schema import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.sim import noise as N
from imaginenav_eval.sim.noise import NoiseOptions, noise_options

PHI = {1.0: 0.841345, 2.0: 0.977250}  # the standard normal CDF at 1 and 2


def _phi(x: float) -> float:
    return 0.5 * (1 + math.erf(x / math.sqrt(2)))


def _sources(seed=0):
    """The two ways frames get normals: fresh per pixel, and windows of a pool."""
    pool = N.NormalPool(seed, size=1 << 18)
    return [np.random.default_rng(seed), N.NormalSource(np.random.default_rng(seed + 1), pool)]


# ------------------------------------------------------------------------------------------ depth
@pytest.mark.parametrize("which", [0, 1], ids=["fresh", "pooled"])
def test_redwood_depth_lands_on_the_disparity_grid(which):
    src = _sources()[which]
    rng = np.random.default_rng(3)
    d = rng.uniform(0.6, 4.9, (2, 48, 48)).astype(np.float32)
    out = N.redwood_depth(d, src, 1.0, far=5.0)
    ok = out > 0
    assert out.dtype == np.float32 and out.shape == d.shape and ok.mean() > 0.97
    steps = N.REDWOOD_BASELINE / out[ok] / N.REDWOOD_QUANTUM  # the disparity in 1/8 steps: whole numbers
    assert np.abs(steps - np.rint(steps)).max() < 2e-3
    # without noise (multiplier 0): the quantisation alone
    q = N.redwood_depth(d, src, 0.0, far=5.0)
    np.testing.assert_allclose(q, N.REDWOOD_BASELINE / (np.rint(N.REDWOOD_BASELINE / d * 8) / 8), rtol=1e-5)


@pytest.mark.parametrize("which", [0, 1], ids=["fresh", "pooled"])
@pytest.mark.parametrize("mult", [1.0, 0.5, 2.0])
def test_redwood_disparity_noise_has_its_sigma(which, mult):
    """A flat image whose disparity sits sigma*mult/... above a 1/8 boundary: the share of readings quantised
    to the upper step is Phi(offset / (0.027778 * mult)), so a wrong sigma or multiplier moves it."""
    src = _sources(int(mult * 10))[which]
    boundary = 140.5 / 8  # between disparity steps 140 and 141
    disp = boundary + N.REDWOOD_DISPARITY_SIGMA  # one (unscaled) sigma above it
    d = np.full((6, 64, 64), N.REDWOOD_BASELINE / disp, np.float32)  # flat: the jitter changes nothing
    out = N.redwood_depth(d, src, mult, far=5.0)
    up = np.isclose(N.REDWOOD_BASELINE / out, 141 / 8, rtol=1e-5).mean()
    # step 141 holds disparities in [140.5/8, 141.5/8): noise in [-o, 1/8 - o), o = one unscaled sigma
    o, sigma = N.REDWOOD_DISPARITY_SIGMA, N.REDWOOD_DISPARITY_SIGMA * mult
    want = _phi((N.REDWOOD_QUANTUM - o) / sigma) - _phi(-o / sigma)  # 0.841 (x1), 0.977 (x0.5), 0.652 (x2)
    assert abs(up - want) < 0.015, (up, want)


@pytest.mark.parametrize("which", [0, 1], ids=["fresh", "pooled"])
def test_redwood_pixel_jitter_reads_neighbours_at_its_rate(which):
    """Columns alternating 1 m / 3 m: a reading from the neighbouring column (a shift of rint(N(0, 0.25²))
    = ±1, probability 2(1 - Phi(2)) = 4.55 %) shows the other depth."""
    src = _sources(5)[which]
    cb = np.where(np.arange(64) % 2 == 0, 1.0, 3.0).astype(np.float32)[None, None, :].repeat(64, 1).repeat(6, 0)
    out = N.redwood_depth(cb, src, 1.0, far=5.0)
    flipped = np.abs(out - cb) > 0.5
    assert abs(flipped.mean() - 2 * (1 - PHI[2.0])) < 0.006
    out2 = N.redwood_depth(cb, src, 2.0, far=5.0)  # sigma 0.5 px: 2(1 - Phi(1)) = 31.7 %, edges clamp a little
    assert abs((np.abs(out2 - cb) > 0.5).mean() - 2 * (1 - PHI[1.0])) < 0.02
    rows = np.arange(32, dtype=np.float32)[:, None].repeat(32, 1) + 1.0  # each row its own depth
    j = N.jitter_gather(rows, np.random.default_rng(0), 0.25)
    assert set(np.unique(j - rows).tolist()) <= {-1.0, 0.0, 1.0} and (j[0] >= 1).all() and (j[-1] <= 32).all()


def test_redwood_drops_far_readings_and_keeps_holes():
    rng = np.random.default_rng(0)
    d = np.full((40, 32), 3.0, np.float32)
    d[:8] = 5.0  # the far clip: nothing within range
    d[12:18] = 4.995  # near the far limit: noise beyond it is dropped
    d[24:28] = 0.0  # a hole
    d[30:34] = np.nan
    for mult in (0.0, 1.0):
        out = N.redwood_depth(d, rng, mult, far=5.0)
        assert out.max() <= 5.0 and np.isfinite(out).all()
        assert (out[:7] == 0).all() and (out[25:27] == 0).all() and (out[31:33] == 0).all()  # (jitter: +-1 row)
        assert (out[20:22] > 2.8).all() and (out[20:22] < 3.2).all() and (out[36:] > 2.8).all()
    assert (out[13:17] == 0).any() and (out[13:17] > 4.8).any()  # 9 cm steps at 5 m: some land beyond it
    q = N.redwood_depth(d, rng, 0.0, far=5.0)
    assert (q[24:28] == 0).all() and (q[30:34] == 0).all() and (q[:8] == 0).all()


# ------------------------------------------------------------------------------------------ rgb
@pytest.mark.parametrize("which", [0, 1], ids=["fresh", "pooled"])
@pytest.mark.parametrize("intensity", [0.1, 0.05])
def test_gaussian_rgb_has_the_intensity_as_sigma(which, intensity):
    src = _sources(7)[which]
    x = np.full((6, 64, 64, 3), 128, np.uint8)
    out = N.gaussian_rgb(x, src, intensity)
    assert out.dtype == np.uint8 and out.shape == x.shape
    diff = out.astype(np.float64) - 128
    assert abs(diff.std() - 255 * intensity) < 0.02 * 255 * intensity and abs(diff.mean()) < 0.3
    assert np.allclose(diff, np.rint(diff))
    bright = N.gaussian_rgb(np.full((32, 32, 3), 250, np.uint8), src, 0.05)  # clipped at 255, not wrapped
    assert bright.max() == 255 and bright.min() > 250 - 6 * 0.05 * 255
    assert np.array_equal(N.gaussian_rgb(x, src, 0.0), x)


@pytest.mark.parametrize("far", [5.0, None])
@pytest.mark.parametrize("mult,intensity", [(1.0, 0.1), (2.0, 0.2), (0.0, 0.1)])
def test_in_place_camera_noise_is_depth_then_rgb_bit_for_bit(far, mult, intensity):
    """The simulator's fused path (both maps written over, one call for a frame's draws) gives the bytes
    that redwood_depth then gaussian_rgb give from the same source state, frame after frame."""
    pool = N.NormalPool(3, size=1 << 18)
    noise = noise_options("pointnav-2020", depth_multiplier=mult, rgb=intensity)
    fused, general = (N.NormalSource(np.random.default_rng(11), pool) for _ in range(2))
    rng = np.random.default_rng(0)
    for i in range(12):
        shape = [(32, 32), (6, 32, 32), (24, 40)][i % 3]
        d = rng.uniform(0.05, 7.0, shape).astype(np.float32)
        d[rng.random(shape) < 0.2] = 5.0  # the far clip
        x = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
        got = N.sensor_noise({"depth": d.copy(), "rgb": x.copy()}, noise, fused, far, overwrite=True)
        want_d = N.redwood_depth(d.copy(), general, mult, far=far)
        want_x = N.gaussian_rgb(x.copy(), general, intensity)
        assert got["depth"].tobytes() == want_d.tobytes() and got["rgb"].tobytes() == want_x.tobytes(), i
    taken = [p for key, p in fused._plans.items() if key[0] == "camera"]
    assert len(taken) == 3 and all(p is not False for p in taken) == (mult > 0)

# ------------------------------------------------------------------------------------------ actuation
@pytest.mark.parametrize("kind", ["move", "turn"])
@pytest.mark.parametrize("mult", [0.5, 1.0])
def test_actuation_errors_follow_the_locobot_table(kind, mult):
    rng = np.random.default_rng(11)
    e = np.array([N.actuation_error(rng, kind, mult) for _ in range(20000)])
    mean = mult * np.array(N.LOCOBOT[kind]["mean"])
    sigma = mult * np.sqrt(N.LOCOBOT[kind]["variance"])  # habitat-sim's covariance: sigma = sqrt(value)
    # a normal truncated at +-3 sigma keeps its mean; its std is 0.9865 sigma
    assert np.all(np.abs(e.mean(0) - mean) < 4 * sigma / math.sqrt(len(e)))
    np.testing.assert_allclose(e.std(0), 0.9865 * sigma, rtol=0.03)
    assert np.all(np.abs(e - mean) <= 3 * sigma + 1e-12)  # truncated
    assert np.all(np.abs(e - mean).max(0) > 2.8 * sigma)  # ... at 3 sigma, not less


def _open_env(noise, render=False, size=32):
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    house = generate_house(0)
    eps = generate_episodes(house, 3, seed=0, task="objectnav")
    env = NavEnv(render=render, width=size, height=size, noise=noise)
    env.load_house(house)
    return env, eps


def test_env_applies_each_actuation_error_and_dead_reckoning_drifts_by_them():
    """Dead reckoning integrates the commanded actions; the true pose is the commanded motion plus the
    sampled errors, so estimate minus truth is exactly the accumulated error."""
    env, eps = _open_env(noise_options(actuation="locobot", odometry="dead-reckoning"))
    obs = env.reset(eps[0])
    start = env.start_pose.copy()
    est, true = start.copy(), start.copy()
    rot_err = 0.0
    actions = [TURN_LEFT, MOVE_FORWARD, TURN_RIGHT, TURN_RIGHT, MOVE_FORWARD, TURN_LEFT] * 4
    checked = 0
    for a in actions:
        obs, _, done, info = env.step(a)
        if info["collided"]:
            break
        f, lat, r = env.last_actuation_error
        turn = {TURN_LEFT: math.radians(30), TURN_RIGHT: -math.radians(30)}.get(a, 0.0)
        step = 0.25 if a == MOVE_FORWARD else 0.0
        est = compose_pose(est, np.array([0.0, step, 0.0]))
        est[2] = wrap_angle(est[2] + turn)
        true = compose_pose(true, np.array([lat, step + f, 0.0]))  # lateral error: to the right
        true[2] = wrap_angle(true[2] + turn + r)
        rot_err += r
        np.testing.assert_allclose(env.pose[:2], true[:2], atol=1e-9)
        assert abs(wrap_angle(env.pose[2] - true[2])) < 1e-9
        rel = relative_pose(start, est)  # what GPS+compass report: the commanded integration
        np.testing.assert_allclose(obs["gps"], rel[:2], atol=1e-5)
        assert abs(wrap_angle(float(obs["compass"]) - rel[2])) < 1e-5
        # the heading error is the sum of the rotation errors; the turn's error has the turn's sign
        true_compass = relative_pose(start, env.pose)[2]
        assert abs(wrap_angle(true_compass - float(obs["compass"]) - rot_err)) < 1e-5
        checked += 1
        if done:
            break
    assert checked >= 6
    assert math.hypot(*(est[:2] - env.pose[:2])) > 0  # it drifted


def test_turns_overshoot_both_ways():
    """A turn's rotation error has the turn's sign: both directions overshoot by the table's mean."""
    env, eps = _open_env(noise_options(actuation="locobot"))
    for a, sign in ((TURN_LEFT, 1.0), (TURN_RIGHT, -1.0)):
        env.reset(eps[0])
        errs = []
        for _ in range(300):
            yaw0 = env.pose[2]
            env.step(a)
            errs.append(env.last_actuation_error[2])
            assert abs(wrap_angle(env.pose[2] - yaw0 - sign * math.radians(30) - errs[-1])) < 1e-9
        assert abs(np.mean(errs) - sign * 0.023) < 0.015, np.mean(errs)


def test_no_sliding_stays_put_on_collision():
    from imaginenav_eval.sim.env import NavEnv

    for sliding in (True, False):
        env, eps = _open_env(noise_options(sliding=sliding))
        env.reset(eps[0])
        moved = collided = 0
        for _ in range(60):  # straight ahead until walls
            x0 = env.pose.copy()
            _, _, done, info = env.step(MOVE_FORWARD)
            if info["collided"]:
                collided += 1
                moved += int(not np.allclose(env.pose, x0))
            if done:
                break
        assert collided > 0
        assert (moved > 0) == sliding, (sliding, moved)
        assert isinstance(env, NavEnv)


def test_drift_odometry_is_a_random_walk_with_its_sigma():
    sp, sy = 0.1, 0.05
    finals = []
    for k in range(800):
        od = N.Odometry("drift", (sp, sy), np.random.default_rng(k))
        od.reset([0.0, 0.0, 0.0])
        for _ in range(16):  # 4 m, and 16 turns of 30 deg
            od.update((0.25, 0.0), [0.0, 0.0, 0.0], moved=0.25, turned=math.radians(30))
        finals.append(od.pose.copy())
    f = np.array(finals)
    np.testing.assert_allclose(f[:, :2].std(0), [sp * 2.0] * 2, rtol=0.1)  # sigma * sqrt(4 m)
    np.testing.assert_allclose(f[:, 2].std(), sy * math.sqrt(16 * math.radians(30)), rtol=0.1)
    assert np.abs(f.mean(0)).max() < 0.02


def test_oracle_mapping_uses_the_true_pose_under_noisy_odometry():
    """A point the agent believes is 2 m ahead renders 2 m ahead of where it really is."""
    from imaginenav_eval.agent.sim_bridge import SimPrivileged
    from imaginenav_eval.agent.types import odom_pose

    env, eps = _open_env(noise_options(actuation="locobot", odometry="drift", odometry_sigma="0.5,0.5"))
    obs = env.reset(eps[0])
    for a in (TURN_LEFT, MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD):
        obs, *_ = env.step(a)
    priv = SimPrivileged(env)
    believed = odom_pose(obs)
    ahead = compose_pose(believed, np.array([0.0, 2.0, 0.0]))
    fp = priv.to_floor(ahead)
    np.testing.assert_allclose(fp[:2], compose_pose(env.pose, np.array([0.0, 2.0, 0.0]))[:2], atol=1e-9)
    np.testing.assert_allclose(priv.to_odom(fp), ahead, atol=1e-9)
    assert not np.allclose(env.odometry_pose, env.pose)  # the estimate is off: the mapping mattered


# ------------------------------------------------------------------------------------------ seeding
def test_streams_are_seeded_by_run_and_episode():
    a = N.episode_streams(0, "grid/house_000000.glb", "ep1")["sensors"].random(4)
    b = N.episode_streams(0, "grid/house_000000.glb", "ep1")["sensors"].random(4)
    c = N.episode_streams(0, "grid/house_000000.glb", "ep2")["sensors"].random(4)
    d = N.episode_streams(1, "grid/house_000000.glb", "ep1")["sensors"].random(4)
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes() and a.tobytes() != d.tobytes()


def test_env_noise_reproduces_per_episode_whatever_ran_before():
    """Same seed and episode: the same bytes, also after another episode in the same env (so -j does not
    matter); another episode: other noise."""
    preset = noise_options("pointnav-2020")
    env1, eps = _open_env(preset, render=True)
    env2, _ = _open_env(preset, render=True)

    def play(env, ep):
        obs = env.reset(ep)
        frames = [obs["rgb"].tobytes() + obs["depth"].tobytes()]
        for a in (MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD):
            obs, *_ = env.step(a)
            frames.append(obs["rgb"].tobytes() + obs["depth"].tobytes() + env.pose.tobytes())
        frames.append(b"".join(v.tobytes() for v in env.panorama().values()))
        return frames

    play(env1, eps[1])
    assert play(env1, eps[0]) == play(env2, eps[0])
    clean = env2.render_at(env2.pose, env2.pitch)  # render_at (the oracle's views) stays clean
    assert clean["depth"].min() > 0 and clean["rgb"].tobytes() == env2.render_at(env2.pose)["rgb"].tobytes()
    a, b = play(env1, eps[0]), play(env1, eps[1])
    assert a[0] != b[0]
    env1.close()
    env2.close()


def test_noise_none_leaves_observations_as_they_were():
    from imaginenav_eval.sim.env import NavEnv

    none_like = noise_options("pointnav-2020", depth="none", rgb=0.0, actuation="none", sliding=True)
    assert none_like.is_none and none_like == NoiseOptions()
    _, eps = _open_env(NoiseOptions())
    logs = []
    for kw in ({}, {"noise": NoiseOptions()}, {"noise": none_like}):
        env = NavEnv(width=32, height=32, **kw)
        obs = env.reset(eps[0])
        log = [obs["rgb"].tobytes(), obs["depth"].tobytes(), obs["gps"].tobytes()]
        for a in [MOVE_FORWARD] * 8 + [TURN_LEFT, MOVE_FORWARD, TURN_RIGHT] * 3:
            obs, r, done, info = env.step(a)
            log += [obs["rgb"].tobytes(), obs["depth"].tobytes(), obs["gps"].tobytes(), obs["compass"].tobytes(),
                    env.pose.tobytes(), repr(r).encode(), repr(info["collided"]).encode()]
        clean = env.render_at(env.pose, env.pitch)
        assert obs["rgb"].tobytes() == clean["rgb"].tobytes() and obs["depth"].tobytes() == clean["depth"].tobytes()
        assert env.true_odometry and np.array_equal(env.odometry_pose, env.pose)
        logs.append(log)
        env.close()
    assert logs[0] == logs[1] == logs[2]


# ------------------------------------------------------------------------------------------ options
def test_presets_labels_and_json_round_trip():
    p = noise_options("pointnav-2020")
    assert (p.depth, p.depth_multiplier, p.rgb, p.actuation, p.actuation_multiplier, p.sliding, p.odometry) == \
        ("redwood-like", 1.0, 0.1, "locobot", 0.5, False, "true")
    assert NoiseOptions.from_json(json.loads(json.dumps(p.to_json()))) == p
    assert noise_options("none").label() == "none" and p.label().startswith("pointnav-2020: depth redwood-like")
    q = noise_options("pointnav-2020", odometry="drift", odometry_sigma="0.1")
    assert q.preset == "pointnav-2020+custom" and q.odometry_sigma == (0.1, 0.1)


# ------------------------------------------------------------------------------------------ CLI
@pytest.fixture(scope="module")
def episodes_file(tmp_path_factory):
    from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes

    eps, houses, _ = generate_split_episodes([0], {"objectnav": 2}, 0, progress=False)
    path = tmp_path_factory.mktemp("noise") / "eps.json.gz"
    save_episodes(path, eps, houses)
    return path


TINY = ["--size", "32", "--max-steps", "25", "--maps", "0", "--no-progress"]


def test_tiny_eval_under_the_preset_records_the_noise(episodes_file, tmp_path):
    args = ["eval", "--episodes", episodes_file, "--agent", "fbe", *TINY, "--noise", "pointnav-2020",
            "--odometry", "dead-reckoning"]
    res = run_cli(*args, "--out", tmp_path / "a")
    assert res.exit_code == 0, res.output
    rows = result_lines(tmp_path / "a")
    assert len(rows) == 2 and all(r["noise"].startswith("pointnav-2020+custom: depth redwood-like") for r in rows)
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())["config"]
    assert cfg["noise"]["odometry"] == "dead-reckoning" and cfg["noise"]["actuation_multiplier"] == 0.5
    assert json.loads((tmp_path / "a" / "card.json").read_text())["noise"]["sliding"] is False
    assert "noise: pointnav-2020+custom" in (tmp_path / "a" / "summary.md").read_text()
    # the same run again reproduces every episode (paths, metrics); without noise the paths differ
    assert run_cli(*args, "--out", tmp_path / "b").exit_code == 0
    keep = ("path", "steps", "collisions", "spl", "distance_to_goal", "trace")
    assert [{k: r[k] for k in keep} for r in rows] == [{k: r[k] for k in keep} for r in result_lines(tmp_path / "b")]
    res = run_cli("eval", "--episodes", episodes_file, "--agent", "fbe", *TINY, "--out", tmp_path / "c")
    assert res.exit_code == 0, res.output
    clean = result_lines(tmp_path / "c")
    assert [r["path"] for r in clean] != [r["path"] for r in rows] and {r["noise"] for r in clean} == {"none"}
    assert "noise" not in json.loads((tmp_path / "c" / "config.json").read_text())["config"]


@pytest.mark.parametrize("args,needles", [
    (["--noise", "habitat"], ["--noise 'habitat'", "pointnav-2020"]),
    (["--depth-noise", "kinect"], ["--depth-noise 'kinect'", "redwood-like"]),
    (["--actuation-noise", "spot"], ["--actuation-noise 'spot'", "locobot"]),
    (["--odometry", "gps"], ["--odometry 'gps'", "dead-reckoning"]),
    (["--depth-noise-multiplier", "-1"], ["--depth-noise-multiplier -1", "non-negative"]),
    (["--actuation-noise-multiplier", "-0.5"], ["--actuation-noise-multiplier -0.5", "non-negative"]),
    (["--rgb-noise", "-0.1"], ["--rgb-noise -0.1", "non-negative"]),
    (["--odometry", "drift", "--odometry-sigma", "-0.1"], ["--odometry-sigma -0.1", "non-negative"]),
    (["--odometry-sigma", "0.1"], ["--odometry-sigma 0.1", "--odometry drift"]),
    (["--agent", "oracle", "--odometry", "dead-reckoning"], ["--odometry dead-reckoning", "--agent oracle",
                                                             "true pose"]),
    (["--agent", "imaginenav", "--imagination", "uniform", "--memory", "none", "--controller", "oracle",
      "--odometry", "drift"], ["--odometry drift", "--controller oracle"]),
])
def test_bad_noise_options_are_one_line_errors(episodes_file, tmp_path, args, needles):
    out = tmp_path / "run"
    one_line_error(run_cli("eval", "--episodes", episodes_file, *TINY, "--out", out, *args), *needles)
    assert not out.exists()


def test_other_commands_take_the_noise_options(tmp_path):
    one_line_error(run_cli("collect-demos", "--out", tmp_path / "d", "--sim-noise", "bogus"), "--sim-noise 'bogus'")
    one_line_error(run_cli("collect-demos", "--out", tmp_path / "d", "--odometry", "drift"), "--odometry drift",
                   "demonstrators")
    one_line_error(run_cli("bench", "sim", "--noise", "x"), "--noise 'x'")
    one_line_error(run_cli("sim", "show", "--out", tmp_path / "s", "--rgb-noise", "-1"), "--rgb-noise -1")
    for cmd in (["eval"], ["eval", "ablation"], ["eval", "pointnav"], ["bench", "sim"], ["bench", "eval"],
                ["sim", "show"]):
        text = run_cli(*cmd, "--help").output
        assert "--noise" in text and "--odometry" in text and "--no-sliding" in text, cmd
    text = run_cli("collect-demos", "--help").output
    assert "--sim-noise" in text and "--noise " in text


def test_sim_show_writes_the_noisy_frame_beside_the_clean_one(tmp_path):
    res = run_cli("sim", "show", "--seed", "1", "--size", "32", "--out", tmp_path / "h", "--noise", "pointnav-2020")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "h" / "noise.png").exists()
    assert json.loads((tmp_path / "h" / "card.json").read_text())["noise"]["depth"] == "redwood-like"


def test_demos_under_noise_record_it_and_build_a_dataset(tmp_path):
    demos, pairs = tmp_path / "demos", tmp_path / "pairs"
    res = run_cli("collect-demos", "--seeds", "0", "-n", "1", "--episodes-per-house", "1", "--size", "32",
                  "--max-steps", "40", "--sim-noise", "pointnav-2020", "--out", demos, "--no-progress")
    assert res.exit_code == 0, res.output
    meta = json.loads((demos / "card.json").read_text())["meta"]
    assert meta["sim_noise"]["label"].startswith("pointnav-2020") and meta["config"]["sim_noise"]["rgb"] == 0.1
    res = run_cli("build-dataset", demos, "--out", pairs, "--horizon", "3", "--val-fraction", "0")
    assert res.exit_code == 0, res.output
    assert "sim_noise" in (pairs / "card.json").read_text()
