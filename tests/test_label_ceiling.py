"""`eval label-ceiling`: the forked randomness, the replay, the two predictors and the command."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from clitools import one_line_error, run_cli

import imaginenav_eval
from imaginenav_eval.demonstrators import make_demonstrator
from imaginenav_eval.demonstrators.ceiling import (
    CeilingOptions,
    _Counter,
    _Enough,
    _ForkedRng,
    _ReplayEnv,
    neighbour_predictions,
    score,
    theta_class,
)
from imaginenav_eval.evaluation.splits import load_split
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house


def test_forked_rng_is_the_base_stream_until_the_fork():
    counter = _Counter()
    plain = np.random.default_rng([1, 2])
    ref = _ForkedRng([1, 2], None, 0, counter)
    fork = _ForkedRng([1, 2], [9], 3, counter)
    for n in range(6):
        counter.n = n
        a, b = ref.random(), fork.random()
        assert a == plain.random()
        assert (a == b) == (n < 3)


@pytest.fixture(scope="module")
def env():
    e = NavEnv(width=64, height=64)
    yield e
    e.close()


def test_replay_follows_the_recorded_path_then_draws_afresh(env):
    seed = load_split("grid-val").seeds[0]
    ep = generate_episodes(generate_house(seed), 1, seed=0, task="objectnav")[0]
    demo = make_demonstrator("human-like")
    counter = _Counter()
    ref = _ReplayEnv(env, counter)
    demo.run(ref, ep, _ForkedRng([0, 1], None, 0, counter))
    recorded = np.stack(ref.poses)
    assert len(recorded) > 30
    t, T = 20, 11
    ends = []
    for d in range(6):
        counter = _Counter()
        rep = _ReplayEnv(env, counter, stop_after=t + T)
        with pytest.raises(_Enough):
            demo.run(rep, ep, _ForkedRng([0, 1], [d], t, counter))
        poses = np.stack(rep.poses)
        assert len(poses) == t + T + 1
        np.testing.assert_array_equal(poses[:t + 1], recorded[:t + 1])  # the same state at t
        ends.append(poses[-1])
    # the same fork seed replays the same continuation
    counter = _Counter()
    rep = _ReplayEnv(env, counter, stop_after=t + T)
    with pytest.raises(_Enough):
        demo.run(rep, ep, _ForkedRng([0, 1], [0], t, counter))
    np.testing.assert_array_equal(rep.poses[-1], ends[0])
    # fresh randomness from the start (t = 0: the look-around's direction is drawn again) changes the path
    starts = []
    for d in range(6):
        counter = _Counter()
        rep = _ReplayEnv(env, counter, stop_after=T)
        with pytest.raises(_Enough):
            demo.run(rep, ep, _ForkedRng([0, 1], [d], 0, counter))
        starts.append(tuple(np.round(rep.poses[-1], 6)))
    assert len(set(starts)) > 1


def _pool_rows(rng, n, f, noise):
    pose = np.column_stack([rng.uniform(0, 4, n), rng.uniform(0, 4, n), rng.choice(np.radians([0, 90, 180]), n)])
    return np.column_stack([pose, f(pose) + noise * rng.standard_normal((n, 3))])


def _labels(pose):
    return np.column_stack([np.sin(pose[:, 0]), 1.0 + 0.5 * pose[:, 1], np.radians(30) * np.sign(pose[:, 0] - 2)])


def _synthetic(noise_fn, n_eps=30, per=80, seed=0):
    rng = np.random.default_rng(seed)
    pools, states = {7: []}, []
    for e in range(n_eps):
        rows = _pool_rows(rng, per, noise_fn, 0.0)
        pools[7].append((f"e{e}", rows))
        for r in rows[:5]:
            states.append({"episode_id": f"e{e}", "house": 7, "pose": r[:3].tolist(), "label": r[3:].tolist()})
    return pools, states


def test_neighbours_see_a_label_that_the_pose_decides_and_nothing_in_noise():
    cfg = CeilingOptions(radius_m=0.25, max_yaw_deg=15, min_neighbours=3)
    pools, states = _synthetic(_labels)
    r = score(states, pools, cfg)
    nb = r["neighbours"]
    assert nb["covered"] > 0.8 * nb["scored"]
    for dim in ("dx", "dy"):
        assert nb["dims"][dim]["gain_neighbours"]["value"] > 0.8, nb["dims"][dim]
    assert nb["dtheta_class_accuracy"]["neighbours_over_majority_pp"]["value"] > 30

    rng = np.random.default_rng(5)

    def noise(pose):  # labels independent of the pose
        return np.column_stack([rng.standard_normal(len(pose)), rng.standard_normal(len(pose)),
                                np.radians(30) * rng.integers(-1, 2, len(pose))])

    pools, states = _synthetic(noise)
    nb = score(states, pools, cfg)["neighbours"]
    for dim in ("dx", "dy"):
        g = nb["dims"][dim]["gain_neighbours"]
        assert g["value"] < 0.1 and g["ci95"][0] < 0 < g["ci95"][1] + 0.1, g


def test_neighbours_leave_out_the_pairs_own_episode():
    cfg = CeilingOptions(min_neighbours=1)
    row = np.array([[1.0, 1.0, 0.0, 0.5, 1.0, 0.0]])
    pools = {3: [("a", row), ("b", row + [0.1, 0, 0, 1.0, 1.0, 0])]}
    states = [{"episode_id": "a", "house": 3, "pose": [1.0, 1.0, 0.0]}]
    pred, _, counts = neighbour_predictions(states, pools, cfg)
    assert counts[0] == 1
    np.testing.assert_allclose(pred[0], [1.5, 2.0, 0.0])


def test_ceiling_is_perfect_on_repeated_draws_and_nothing_on_independent_ones():
    cfg = CeilingOptions(min_neighbours=1000)  # no neighbour study here
    rng = np.random.default_rng(1)

    def draw():
        return [float(rng.normal()), float(rng.normal() + 1), math.radians(30) * int(rng.integers(-1, 2))]

    pools = {1: [("e0", np.asarray([[0.0, 0.0, 0.0] + draw() for _ in range(2000)]))]}  # the labels' distribution
    same, indep = [], []
    for i in range(40):
        lab = draw()
        base = {"episode_id": f"e{i % 10}", "house": 1, "pose": [0.0, 0.0, 0.0], "label": lab}
        same.append(base | {"draws": [lab] * 6})
        draws = [draw() for _ in range(6)]
        indep.append(base | {"draws": draws})
    c = score(same, pools, cfg)["ceiling"]
    assert all(c["dims"][d]["gain_ceiling"]["value"] == 1.0 for d in ("dx", "dy", "dtheta"))
    c = score(indep, pools, cfg)["ceiling"]
    assert c["scored"] == 40 and c["draws"] == 240
    for d in ("dx", "dy"):
        assert c["dims"][d]["gain_ceiling"]["value"] < 0.05, c["dims"][d]


def test_theta_class():
    np.testing.assert_array_equal(theta_class(np.radians([-30, -1, 0, 14, 16, 30])), [-1, 0, 0, 0, 1, 1])


def test_label_ceiling_command_is_reproducible_and_checks_its_input(tmp_path):
    args = ("eval", "label-ceiling", "--houses", 1, "--episodes-per-house", 3, "--states", 3, "--draw-states", 1,
            "--draws", 2, "--size", 64, "--min-neighbours", 1, "--no-progress")
    res = run_cli(*args, "--out", tmp_path / "a")
    assert res.exit_code == 0, res.output
    assert "MAE gain over the mean" in res.output
    card = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert card["artifact"] == "label-ceiling" and "privileged semantics" in card["privileged"]
    assert card["result"]["episodes"] == 3 and card["result"]["ceiling"]["replayed"] == 3
    assert (tmp_path / "a" / "ceiling.png").stat().st_size > 0
    assert "Pose neighbours" in (tmp_path / "a" / "summary.md").read_text()
    assert run_cli(*args, "--out", tmp_path / "b").exit_code == 0
    again = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert again["result"] == card["result"]

    one_line_error(run_cli(*args, "--out", tmp_path / "a"), "already exists")
    one_line_error(run_cli("eval", "label-ceiling", "--draws", 1, "--out", tmp_path / "c"), "--draws")
    one_line_error(run_cli("eval", "label-ceiling", "--states", 2, "--draw-states", 3, "--out", tmp_path / "c"),
                   "--draw-states")
    one_line_error(run_cli("eval", "label-ceiling", "--radius", 0, "--out", tmp_path / "c"), "--radius")
    one_line_error(run_cli("eval", "label-ceiling", "--w2i", tmp_path / "nope", "--out", tmp_path / "c"), "--w2i")
    pointnav = Path(imaginenav_eval.__file__).parent / "models" / "pointnav-grid-v1"
    one_line_error(run_cli("eval", "label-ceiling", "--w2i", pointnav, "--houses", 1, "--out", tmp_path / "c"),
                   "not a where2imagine")
    one_line_error(run_cli("eval", "label-ceiling", "--split", "nope", "--out", tmp_path / "c"), "unknown split")
    assert not (tmp_path / "c").exists()
