import pytest

from imaginenav_eval.sim.metrics import aggregate, episode_metrics, path_length, soft_spl, spl


def test_spl_hand_made_paths():
    # a straight 4 m path for a 4 m shortest path: SPL 1
    assert spl(True, 4.0, path_length([(0, 0), (4, 0)])) == 1.0
    # detour: 4 m shortest, 5 m walked
    assert spl(True, 4.0, path_length([(0, 0), (0, 3), (4, 3)])) == pytest.approx(4 / 7)
    assert spl(False, 4.0, 4.0) == 0.0
    # shorter than shortest (stops within the goal radius): capped at 1
    assert spl(True, 4.0, 3.9) == 1.0


def test_soft_spl_and_episode_metrics():
    assert soft_spl(1.0, 4.0, 5.0) == pytest.approx((1 - 1 / 4) * 4 / 5)
    assert soft_spl(5.0, 4.0, 5.0) == 0.0
    m = episode_metrics(called_stop=True, distance_to_goal=0.05, start_distance=4.0, path_length=5.0, steps=30,
                        collisions=2)
    assert m["success"] == 1.0 and m["spl"] == pytest.approx(0.8) and m["soft_spl"] == pytest.approx(
        (1 - 0.05 / 4) * 0.8)
    m = episode_metrics(called_stop=False, distance_to_goal=0.0, start_distance=4.0, path_length=5.0, steps=500,
                        collisions=0)
    assert m["success"] == 0.0  # never called STOP
    m = episode_metrics(called_stop=True, distance_to_goal=0.3, start_distance=4.0, path_length=5.0, steps=30,
                        collisions=0)
    assert m["success"] == 0.0  # stopped too far


def test_aggregate_bootstrap_ci_is_seeded_and_brackets_mean():
    eps = [{"success": float(i % 2), "spl": 0.5 * (i % 2), "soft_spl": 0.4, "distance_to_goal": 1.0, "steps": 10,
            "collisions": 0} for i in range(40)]
    a = aggregate(eps, seed=1)
    b = aggregate(eps, seed=1)
    assert a == b
    assert a["success"]["mean"] == 0.5
    assert a["success"]["ci_low"] < 0.5 < a["success"]["ci_high"]
    assert a["episodes"] == 40
