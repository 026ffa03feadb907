import math

import numpy as np
import pytest

from imaginenav_data.poses import relative_pose
from imaginenav_data.schema import STOP
from imaginenav_eval.demonstrators import make_demonstrator
from imaginenav_eval.demonstrators.collect import CollectOptions, collect_demos
from imaginenav_eval.evaluation.splits import load_split
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house


@pytest.fixture(scope="module")
def env():
    e = NavEnv()
    yield e
    e.close()


@pytest.fixture(scope="module")
def human_runs(env):
    demo = make_demonstrator("human-like")
    runs = []
    for seed in load_split("grid-train").seeds[:4]:
        h = generate_house(seed)
        for ep in generate_episodes(h, 4, seed=0, task="objectnav"):
            runs.append((h, ep, demo.run(env, ep, np.random.default_rng([seed, len(runs)]))))
    return runs


def test_human_like_succeeds_and_stops_near_target(human_runs):
    succ = [r["metrics"]["success"] for _, _, r in human_runs]
    assert len(succ) == 16
    assert np.mean(succ) >= 0.9
    for _, _, r in human_runs:
        if r["metrics"]["success"]:
            assert r["labels"][-1] == STOP
        assert len(r["labels"]) == len(r["frames"])


def test_human_like_looks_around_then_explores(human_runs):
    # starts by turning on the spot, and its paths are longer than the oracle's (it searches)
    # (unless the target is in sight from the start, when it walks straight to it)
    look = [set(r["labels"][:6]) <= {2, 3} for _, _, r in human_runs]
    assert np.mean(look) >= 0.6
    spl = np.mean([r["metrics"]["spl"] for _, _, r in human_runs])
    assert 0.2 < spl < 0.95


def test_waypoints_eleven_steps_ahead_lie_along_free_space(human_runs):
    free, total = 0, 0
    for h, _, r in human_runs:
        poses = np.stack([f["pose"] for f in r["frames"]])
        rel = relative_pose(poses[:-11], poses[11:])
        for t in range(len(rel)):
            if abs(rel[t, 2]) <= math.radians(30) and np.hypot(rel[t, 0], rel[t, 1]) > 0.5:
                total += 1
                a, b = poses[t], poses[t + 11]
                free += h.navgrid.segment_free(a[0], a[1], b[0], b[1])
    assert total > 50
    assert free / total >= 0.8


def test_shortest_path_noise_records_expert_labels(env):
    h = generate_house(1000)
    ep = generate_episodes(h, 1, seed=0, task="pointnav")[0]
    assert 1.0 <= ep.geodesic_distance <= 8.0
    demo = make_demonstrator("shortest-path", noise=0.3)
    r = demo.run(env, ep, np.random.default_rng(0))
    labels, executed = np.asarray(r["labels"]), np.asarray(r["executed"])
    assert len(labels) == len(executed) == len(r["frames"])
    differ = np.mean(labels != executed)
    assert 0.05 < differ < 0.45  # about noise * 2/3 (a random action can match the expert's)
    clean = make_demonstrator("shortest-path").run(env, ep, np.random.default_rng(0))
    assert clean["metrics"]["success"] == 1.0 and clean["labels"] == clean["executed"]
    with pytest.raises(ValueError):
        make_demonstrator("shortest-path", noise=1.5)


def _bytes(path):
    return (path / "trajectories.parquet").read_bytes()


def test_collect_is_deterministic_and_independent_of_workers(tmp_path):
    # -j 2 plays a house's episodes in one unit (here 3), and stops inside the second house's unit
    cfg = CollectOptions(demonstrator="shortest-path", task="pointnav", episodes=5, episodes_per_house=3, size=64,
                        noise=0.1)
    seeds = load_split("grid-train").seeds[:3]
    a = collect_demos(tmp_path / "a", cfg, seeds, progress=False)
    collect_demos(tmp_path / "b", cfg, seeds, progress=False)
    collect_demos(tmp_path / "c", cfg, seeds, workers=2, progress=False)
    assert a["episodes"] == 5
    assert _bytes(tmp_path / "a") == _bytes(tmp_path / "b") == _bytes(tmp_path / "c")
    card = (tmp_path / "a" / "card.json").read_text()
    assert '"privileged_semantics": true' in card


def test_collect_reads_back_as_trajectories(tmp_path):
    from imaginenav_data.trajectories import read_trajectories

    cfg = CollectOptions(episodes=2, episodes_per_house=2, size=64)
    collect_demos(tmp_path / "d", cfg, load_split("grid-train").seeds[:1], progress=False)
    eps = list(read_trajectories(tmp_path / "d"))
    assert len(eps) == 2
    for e in eps:
        assert e.rgb.shape[1:] == (64, 64, 3) and e.depth.shape[1:] == (64, 64)
        assert e.goal["type"] == "objectnav" and e.goal["category"]
        assert e.scene_id.startswith("grid/house_")
        assert np.all(np.isfinite(e.pose))


def test_collect_fails_cleanly_without_output(tmp_path):
    from imaginenav_data.errors import UserError

    cfg = CollectOptions(episodes=50, episodes_per_house=1, size=32)
    with pytest.raises(UserError, match="only 1 of 50"):
        collect_demos(tmp_path / "e", cfg, [1000], progress=False)
    assert not (tmp_path / "e").exists()
    assert not any(p.name.startswith(".e") for p in tmp_path.iterdir())


def test_collect_plays_an_episode_file_in_file_order(tmp_path):
    from imaginenav_eval.demonstrators.collect import load_given_episodes
    from imaginenav_eval.sim.episodes import save_episodes

    houses = {s: generate_house(s) for s in (1001, 1000)}
    eps = generate_episodes(houses[1001], 2, seed=4) + generate_episodes(houses[1000], 1, seed=4)
    eps = [eps[0], eps[2], eps[1]]  # interleave houses
    f = save_episodes(tmp_path / "e.json", eps, houses)
    given = load_given_episodes(f, "human-like")
    s = collect_demos(tmp_path / "d", CollectOptions(episodes=3, size=32), given=given, progress=False)
    from imaginenav_data.trajectories import list_episodes

    assert [r.episode_id for r in list_episodes(tmp_path / "d")] == [e.episode_id for e in eps]
    assert s["episodes"] == 3
    assert (tmp_path / "d" / "trajectories.png").exists()


def test_work_units_keep_a_house_with_one_worker():
    """With several workers a unit holds up to HOUSE_CHUNK episodes of one house (so the house is
    generated by one worker, not by each that plays one of its episodes); with one, one episode."""
    from imaginenav_eval.demonstrators.collect import HOUSE_CHUNK, given_units, work_units
    from imaginenav_eval.sim.episodes import NavEpisode

    assert HOUSE_CHUNK == 4
    assert work_units([7, 3], 2, workers=2) == [("sample", 7, (0, 1)), ("sample", 3, (0, 1))]
    assert work_units([7], 10, workers=2) == [("sample", 7, (0, 1, 2, 3)), ("sample", 7, (4, 5, 6, 7)),
                                              ("sample", 7, (8, 9))]
    assert work_units([7], 3, workers=1) == [("sample", 7, (0,)), ("sample", 7, (1,)), ("sample", 7, (2,))]
    eps = [NavEpisode(str(i), f"grid/house_00000{s}.glb", "objectnav", (0, 0, 0), "bed", [1], 1.0, 1.0)
           for i, s in enumerate([1, 1, 2, 2, 2, 2, 2, 1])]
    assert given_units(eps, workers=2) == [("given", (0, 1)), ("given", (2, 3, 4, 5)), ("given", (6,)),
                                           ("given", (7,))]
    assert given_units(eps, workers=1) == [("given", (i,)) for i in range(8)]
