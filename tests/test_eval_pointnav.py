"""eval pointnav: the GPS+compass goal conversion, failure classification, and a tiny end-to-end run."""

import json
import math

import numpy as np
import pytest
import test_data_helpers as h

from imaginenav_data.schema import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT


def test_goal_from_gps_compass_matches_the_floor_frame():
    """What the policy is given (start-frame goal + GPS+compass) equals the true goal in the agent's frame."""
    from imaginenav_data.poses import relative_pose
    from imaginenav_eval.agent.types import odom_pose
    from imaginenav_eval.evaluation.pointnav import _goal_in_start_frame, pointnav_episodes
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_train.pointnav import goal_in_frame

    eps, source = pointnav_episodes("grid-val", per_scene=2, limit=2)
    assert source["split"] == "grid-val" and all(e.task == "pointnav" for e in eps)
    env = NavEnv(render=False)
    rng = np.random.default_rng(0)
    for ep in eps:
        obs = env.reset(ep)
        goal = _goal_in_start_frame(ep)
        for _ in range(15):
            got = relative_pose(odom_pose(obs), np.array([goal[0], goal[1], 0.0]))[:2]
            want = goal_in_frame(env.pose[None], ep.goal_position)[0]
            assert np.allclose(got, want, atol=1e-4), (got, want)
            obs, _, done, _ = env.step(int(rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT])))


def test_failure_kinds():
    from imaginenav_eval.evaluation.pointnav import classify

    base = {"success": 0.0, "called_stop": False, "steps": 40, "collisions": 0}
    spin = np.array([[1.0, 1.0, i * math.pi / 6] for i in range(41)])
    walk = np.array([[1.0 + 0.25 * i, 1.0, 0.0] for i in range(41)])
    assert classify(dict(base, success=1.0, called_stop=True), walk, 40) == "success"
    assert classify(dict(base, called_stop=True), walk, 40) == "early_stop"
    assert classify(dict(base, collisions=20), walk, 40) == "stuck"
    assert classify(base, spin, 40) == "loop"
    assert classify(base, walk, 40) == "timeout"


def test_summary_breakdowns():
    from imaginenav_eval.evaluation.pointnav import summarise

    rows = []
    for i in range(6):
        ok = i % 2 == 0
        rows.append({"success": float(ok), "spl": 0.9 if ok else 0.0, "soft_spl": 0.5, "distance_to_goal": 0.1,
                     "steps": 20, "collisions": i, "outcome": "success" if ok else "loop",
                     "start_bearing_deg": 170.0 if i < 3 else 10.0, "geodesic_distance": 2.0 + i,
                     "actions": [TURN_LEFT if i < 3 else MOVE_FORWARD]})
    s = summarise(rows)
    assert s["aggregate"]["success"]["mean"] == pytest.approx(0.5)
    assert s["outcomes"]["loop"]["episodes"] == 3
    assert s["goal_behind"] == {"episodes": 3, "first_action_is_a_turn": 3, "success": pytest.approx(2 / 3)}
    assert s["by_start_bearing"]["ahead (|phi| <= 60)"]["episodes"] == 3
    assert s["collisions"]["episodes_with_any"] == 5


def test_eval_end_to_end_in_unseen_houses(tmp_path):
    """A (tiny, untrained) policy checkpoint through the CLI: summary card, episodes.csv, failure map."""
    import torch

    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.pointnav import PointNavTrainOptions, build_policy

    torch.manual_seed(0)
    cfg = PointNavTrainOptions(depth_size=16, channels=(4, 4), hidden=8, feature_dim=8, goal_embed=4, action_embed=4)
    conf = {**cfg.model_config(), "data": {"path": "synthetic"}}
    save_checkpoint(tmp_path / "run", "best", build_policy(conf), conf)
    out = tmp_path / "ev"
    r = h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "--split", "grid-val", "--per-scene", "1",
                  "-n", "2", "--max-steps", "12", "--out", out)
    assert r.exit_code == 0, r.output
    card = json.loads((out / "summary.json").read_text())
    assert card["artifact"] == "pointnav-eval" and card["episodes"] == 2
    assert "GPS+compass" in card["sensors"] and "noise-free" in card["sensors"]
    assert set(card["aggregate"]["success"]) == {"mean", "ci_low", "ci_high"}
    assert sum(v["episodes"] for v in card["outcomes"].values()) == 2
    assert (out / "failures.png").is_file() and len((out / "episodes.csv").read_text().splitlines()) == 3
    assert "SR" in r.stdout and str(out) in r.stdout
    # again without --overwrite: refused, the first result kept
    r = h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "-n", "1", "--out", out)
    assert r.exit_code == 2 and "already exists" in r.stderr and (out / "summary.json").is_file()
    bad = tmp_path / "bad"
    h.assert_clean_failure(h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "--split", "grid-train",
                                     "--out", bad), bad, "grid-train")
    h.assert_clean_failure(h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "--device", "tpu",
                                     "--out", bad), bad, "tpu")


def test_dagger_recording_in_training_houses(tmp_path):
    """eval pointnav --dagger-out: policy rollouts in grid-train houses with the expert's labels, trainable data."""
    import torch

    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.pointnav import START_TOKEN, PointNavTrainOptions, build_policy, load_pointnav_data

    torch.manual_seed(1)
    cfg = PointNavTrainOptions(depth_size=16, channels=(4, 4), hidden=8, feature_dim=8, goal_embed=4, action_embed=4)
    conf = {**cfg.model_config(), "data": {"path": "synthetic"}}
    save_checkpoint(tmp_path / "run", "best", build_policy(conf), conf)
    rec, ev = tmp_path / "dagger", tmp_path / "ev"
    r = h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "--split", "grid-train", "--seeds", "1000",
                  "--per-scene", "1", "--max-steps", "6", "--dagger-out", rec, "--out", ev)
    assert r.exit_code == 0, r.output
    d = load_pointnav_data(rec, 16, progress=False)
    assert d.num_episodes == 1 and d.episode_ids[0].startswith("dagger-")
    executed = [int(a) for a in d.prev[1:]]
    actions = json.loads((ev / "summary.json").read_text())["episodes"]
    assert actions == 1 and d.prev[0] == START_TOKEN and len(executed) == len(d.label) - 1
    assert set(d.label.tolist()) <= {0, 1, 2, 3}
    card = json.loads((rec / "card.json").read_text())
    assert card["meta"]["source"] == "imaginenav eval pointnav --dagger-out" and card["meta"]["privileged_semantics"]
    bad = tmp_path / "bad"
    h.assert_clean_failure(h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "--split", "grid-val",
                                     "--dagger-out", bad, "--out", tmp_path / "ev2"), bad, "--dagger-out", "grid-train")


def test_workers_give_the_same_episodes_and_dagger_data(tmp_path):
    """eval pointnav -j 2 plays the episodes in two processes: the same episodes.csv and metrics as -j 1, and the
    same DAgger trajectories, in the same order."""
    import torch

    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.pointnav import PointNavTrainOptions, build_policy, load_pointnav_data

    torch.manual_seed(2)
    cfg = PointNavTrainOptions(depth_size=16, channels=(4, 4), hidden=8, feature_dim=8, goal_embed=4, action_embed=4)
    conf = {**cfg.model_config(), "data": {"path": "synthetic"}}
    save_checkpoint(tmp_path / "run", "best", build_policy(conf), conf)
    got = {}
    for j in ("1", "2"):
        r = h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "--split", "grid-train", "--seeds", "1000..1001",
                      "--per-scene", "2", "--max-steps", "8", "-j", j, "--dagger-out",
                      tmp_path / f"dagger{j}", "--out", tmp_path / f"ev{j}")
        assert r.exit_code == 0, r.output
        card = json.loads((tmp_path / f"ev{j}" / "summary.json").read_text())
        d = load_pointnav_data(tmp_path / f"dagger{j}", 16, progress=False)
        got[j] = ((tmp_path / f"ev{j}" / "episodes.csv").read_text(), card["aggregate"], d.episode_ids,
                  d.label.tolist(), d.prev.tolist(), d.depth.tobytes())
        assert card["episodes"] == 4 and card["config"]["workers"] == int(j)
    assert got["1"] == got["2"]
    bad = tmp_path / "bad"
    h.assert_clean_failure(h.run_cli("eval", "pointnav", "--ckpt", tmp_path / "run", "-j", "0", "--out", bad), bad,
                           "--workers")


def test_two_dagger_rounds_on_the_same_houses_train_together(tmp_path):
    """Each round's rollouts are named after the policy that drove them, so rounds recorded in the same houses
    do not collide when they are trained on together (the trainer refuses an episode id two inputs share)."""
    import torch

    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.pointnav import PointNavTrainOptions, build_policy

    cfg = PointNavTrainOptions(depth_size=16, channels=(4, 4), hidden=8, feature_dim=8, goal_embed=4, action_embed=4)
    conf = {**cfg.model_config(), "data": {"path": "synthetic"}}
    ids = []
    for k in (1, 2):
        torch.manual_seed(10 + k)
        save_checkpoint(tmp_path / f"run{k}", "best", build_policy(conf), conf)
        r = h.run_cli("eval", "pointnav", "--ckpt", tmp_path / f"run{k}", "--split", "grid-train", "--seeds", "1000",
                      "--per-scene", "1", "--max-steps", "5", "--dagger-out", tmp_path / f"d{k}",
                      "--out", tmp_path / f"e{k}")
        assert r.exit_code == 0, r.output
        from imaginenav_train.pointnav import load_pointnav_data

        ids.append(load_pointnav_data(tmp_path / f"d{k}", 16, progress=False).episode_ids[0])
    assert ids[0] != ids[1] and all(i.startswith("dagger-") for i in ids)
    both = load_pointnav_data([tmp_path / "d1", tmp_path / "d2"], 16, progress=False)  # what train pointnav reads
    assert both.num_episodes == 2 and both.episode_ids == ids
