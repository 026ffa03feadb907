"""PointNav policy: learns a tiny corridor task (goals behind included), resume equals uninterrupted,
bad inputs are one-line errors. No simulator: a small kinematic corridor with analytic depth."""

import json
import math

import numpy as np
import pytest
import test_data_helpers as h

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, Episode
from imaginenav_data.trajectories import open_trajectory_writer

SIZE = 16
HFOV = math.radians(79)
CORRIDOR = (0.0, 6.0, -0.6, 0.6)  # x0, x1, y0, y1


def corridor_depth(pose):
    """z-depth (SIZE, SIZE) of the corridor's walls seen from pose (same value down each column)."""
    x, y, yaw = pose
    x0, x1, y0, y1 = CORRIDOR
    cols = np.empty(SIZE, np.float32)
    for c in range(SIZE):
        off = HFOV / 2 * (1 - 2 * (c + 0.5) / SIZE)
        a = yaw + off
        dx, dy = math.cos(a), math.sin(a)
        ts = [t for t in ((x1 - x) / dx if dx > 1e-9 else math.inf, (x0 - x) / dx if dx < -1e-9 else math.inf,
                          (y1 - y) / dy if dy > 1e-9 else math.inf, (y0 - y) / dy if dy < -1e-9 else math.inf)]
        cols[c] = min(ts) * math.cos(off)
    return np.clip(np.repeat(cols[None], SIZE, 0), 0.5, 5.0)


def step(pose, a):
    x, y, yaw = pose
    if a == MOVE_FORWARD:
        x0, x1, y0, y1 = CORRIDOR
        nx, ny = x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw)
        return (min(max(nx, x0 + 0.2), x1 - 0.2), min(max(ny, y0 + 0.2), y1 - 0.2), yaw)
    if a in (TURN_LEFT, TURN_RIGHT):
        yaw = yaw + (math.radians(30) if a == TURN_LEFT else -math.radians(30))
        return (x, y, (yaw + math.pi) % (2 * math.pi) - math.pi)
    return pose


def goal_rel(pose, goal):
    x, y, yaw = pose
    ex, ey = goal[0] - x, goal[1] - y
    return ex * math.sin(yaw) - ey * math.cos(yaw), ex * math.cos(yaw) + ey * math.sin(yaw)


def expert(pose, goal):
    dx, dy = goal_rel(pose, goal)
    if math.hypot(dx, dy) <= 0.15:
        return STOP
    phi = math.atan2(-dx, dy)
    if abs(phi) <= math.radians(16):
        return MOVE_FORWARD
    return TURN_LEFT if phi > 0 else TURN_RIGHT


def sample_start_goal(rng, behind=None):
    sx = float(rng.uniform(0.8, 5.2))
    gx = float(rng.uniform(0.5, 5.5))
    while abs(gx - sx) < 1.0:
        gx = float(rng.uniform(0.5, 5.5))
    goal = (gx, float(rng.uniform(-0.1, 0.1)))
    toward = 0.0 if gx > sx else math.pi
    if behind is None:
        yaw = float(rng.uniform(-math.pi, math.pi))
    else:
        yaw = toward + (math.pi + float(rng.uniform(-0.4, 0.4)) if behind else float(rng.uniform(-0.4, 0.4)))
    return (sx, float(rng.uniform(-0.2, 0.2)), (yaw + math.pi) % (2 * math.pi) - math.pi), goal


def corridor_episode(i, rng, noise=0.2, task="pointnav"):
    pose, goal = sample_start_goal(rng)
    poses, labels, executed = [], [], []
    for _ in range(80):
        poses.append(pose)
        a = expert(pose, goal)
        e = a
        if a != STOP and rng.random() < noise:
            e = int(rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]))
        labels.append(a)
        executed.append(e)
        if a == STOP:
            break
        pose = step(pose, e)
    n = len(poses)
    return Episode.from_arrays(
        f"corridor-{i}", f"corridor/scene_{i % 8}", np.zeros((n, SIZE, SIZE, 3), np.uint8),
        np.stack([corridor_depth(p) for p in poses]), np.asarray(poses), np.asarray(labels),
        goal={"type": task, "position": list(goal)} if task == "pointnav" else {"type": task, "category": "chair"},
        success=labels[-1] == STOP, info={"action_noise": noise, "executed_actions": executed})


def write_corridor(out, n=96, seed=0, **kw):
    rng = np.random.default_rng(seed)
    with open_trajectory_writer(out) as w:
        for i in range(n):
            w.write(corridor_episode(i, rng, **kw))
    return out


TINY = dict(depth_size=SIZE, channels=(8, 8), hidden=32, feature_dim=32, goal_embed=16, action_embed=8)


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    return write_corridor(tmp_path_factory.mktemp("corridor") / "demos")


@pytest.fixture(scope="module")
def corridor_data(corridor):
    from imaginenav_train.pointnav import load_pointnav_data

    return load_pointnav_data(corridor, SIZE, progress=False)


@pytest.fixture(scope="module")
def trained(corridor, corridor_data, tmp_path_factory):
    import torch

    from imaginenav_train.pointnav import PointNavTrainOptions, train_pointnav

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("runs") / "corridor-run"
    cfg = PointNavTrainOptions(epochs=14, batch_size=8, lr=4e-3, bptt=16, val_fraction=0.15, seed=3, **TINY)
    res = train_pointnav(corridor, out, cfg, device="cpu", data=corridor_data, progress=False, log=lambda s: None)
    return out, res


def closed_loop(runner, start, goal, max_steps=60):
    pose = start
    runner.reset()
    actions = []
    for _ in range(max_steps):
        a = runner.act(corridor_depth(pose), goal_rel(pose, goal))
        actions.append(a)
        if a == STOP:
            break
        pose = step(pose, a)
    d = math.hypot(pose[0] - goal[0], pose[1] - goal[1])
    return actions, actions[-1] == STOP and d <= 0.3


def test_data_loader_reads_labels_goals_and_executed_actions(corridor_data):
    from imaginenav_train.pointnav import START_TOKEN, describe_data

    d = corridor_data
    assert d.num_episodes == 96 and d.depth.dtype == np.uint8 and d.depth.shape[1:] == (SIZE, SIZE)
    starts = d.offsets[:-1]
    assert (d.prev[starts] == START_TOKEN).all()
    ends = d.offsets[1:] - 1
    assert (d.label[ends] == STOP).all()
    assert d.label[np.setdiff1d(np.arange(len(d.label)), ends)].min() > STOP  # one STOP per episode
    desc = describe_data(d)
    assert desc["goal_behind_at_start_fraction"] > 0.2
    # goal features: at the last frame the goal is within 0.15 m
    assert (np.hypot(*d.goal_rel[ends].T) <= 0.15 + 1e-5).all()


def test_mirror_batch_swaps_turns_and_negates_bearing(corridor_data):
    from imaginenav_train.pointnav import make_batch

    d0, g0, p0, y0, m0 = make_batch(corridor_data, [0], [False])
    d1, g1, p1, y1, m1 = make_batch(corridor_data, [0], [True])
    assert np.array_equal(d1[0], d0[0][:, :, ::-1])
    assert np.allclose(g1[..., 2], -g0[..., 2]) and np.allclose(g1[..., [0, 1, 3]], g0[..., [0, 1, 3]])
    swap = {STOP: STOP, MOVE_FORWARD: MOVE_FORWARD, TURN_LEFT: TURN_RIGHT, TURN_RIGHT: TURN_LEFT}
    assert [swap[int(a)] for a in y0[0][m0[0]]] == list(y1[0][m1[0]])


def test_policy_learns_the_corridor_and_turns_round(trained):
    from imaginenav_train.pointnav import PointNavRunner

    out, res = trained
    hist = res["history"]
    assert hist[-1]["train_loss"] < 0.6 * hist[0]["train_loss"], hist
    runner = PointNavRunner.from_checkpoint(out)
    rng = np.random.default_rng(123)
    ok_ahead = ok_behind = 0
    turned = 0
    n = 12
    for _ in range(n):
        start, goal = sample_start_goal(rng, behind=False)
        ok_ahead += closed_loop(runner, start, goal)[1]
        start, goal = sample_start_goal(rng, behind=True)
        actions, ok = closed_loop(runner, start, goal)
        ok_behind += ok
        turned += actions[0] in (TURN_LEFT, TURN_RIGHT)
    assert ok_ahead >= 0.8 * n, ok_ahead
    assert ok_behind >= 0.8 * n, ok_behind  # goal behind: the policy turns round and gets there
    assert turned >= 0.8 * n


def test_runner_contract(trained):
    from imaginenav_train.pointnav import PointNavRunner

    runner = PointNavRunner.from_checkpoint(trained[0])
    a = runner.act(np.full((37, 50), 2.0, np.float32), (0.0, 3.0))  # any depth size
    assert a in (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT) and runner.prev_action == a
    assert runner.last_probs.shape == (4,) and abs(runner.last_probs.sum() - 1) < 1e-5
    runner.reset()
    assert runner.hidden is None and runner.steps == 0
    with pytest.raises(ValueError):
        runner.act(np.zeros((4, 4, 3), np.float32), (0.0, 1.0))
    with pytest.raises(ValueError):
        runner.act(np.zeros((16, 16), np.float32), (math.nan, 1.0))


def test_run_folder_and_checkpoint_config(trained):
    out, _ = trained
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["kind"] == "pointnav" and cfg["depth_size"] == SIZE and cfg["class_weights"][STOP] > 1.0
    assert "GPS+compass" in cfg["sensors"]
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 14 and rows[0].startswith("epoch,")
    assert (out / "best.safetensors").is_file() and (out / "state" / "state.pt").is_file()


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path))


def test_resume_equals_uninterrupted(corridor, corridor_data, tmp_path):
    import torch

    from imaginenav_train.pointnav import PointNavTrainOptions, train_pointnav

    torch.set_num_threads(1)
    cfg = PointNavTrainOptions(epochs=3, batch_size=16, lr=3e-3, bptt=8, val_fraction=0.15, seed=5, **TINY)
    kw = dict(device="cpu", data=corridor_data, progress=False, log=lambda s: None)
    train_pointnav(corridor, tmp_path / "a", cfg, **kw)
    r = train_pointnav(corridor, tmp_path / "b", cfg, stop_after_epochs=1, **kw)
    assert r["interrupted_after_epoch"] == 1
    assert len((tmp_path / "b" / "metrics.csv").read_text().splitlines()) == 2
    train_pointnav(None, tmp_path / "b", PointNavTrainOptions(), resume=True, **kw)
    wa, wb = _weights(tmp_path / "a" / "last.safetensors"), _weights(tmp_path / "b" / "last.safetensors")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)

    def losses(p):
        lines = (p / "metrics.csv").read_text().splitlines()
        cols = lines[0].split(",")
        return [[v for c, v in zip(cols, ln.split(",")) if c not in ("frames_per_s", "seconds")] for ln in lines[1:]]

    assert losses(tmp_path / "a") == losses(tmp_path / "b")


def test_same_seed_same_weights(corridor, corridor_data, tmp_path):
    import torch

    from imaginenav_train.pointnav import PointNavTrainOptions, train_pointnav

    cfg = PointNavTrainOptions(epochs=1, batch_size=16, bptt=8, val_fraction=0.15, seed=9, **TINY)
    kw = dict(device="cpu", data=corridor_data, progress=False, log=lambda s: None)
    train_pointnav(corridor, tmp_path / "a", cfg, **kw)
    train_pointnav(corridor, tmp_path / "b", cfg, **kw)
    wa, wb = _weights(tmp_path / "a" / "last.safetensors"), _weights(tmp_path / "b" / "last.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


# ------------------------------------------------------------------ bad inputs through the CLI

def _train(data, out, *extra):
    return h.run_cli("train", "pointnav", "--data", data, "--out", out, "--epochs", "1", "--eval-episodes", "0",
                     "--depth-size", "16", "--hidden", "8", *extra)


def test_bad_objectnav_data(tmp_path):
    data = write_corridor(tmp_path / "objnav", n=4, task="objectnav")
    h.assert_clean_failure(_train(data, tmp_path / "run"), tmp_path / "run", "not 'pointnav'", "corridor-0")


def test_bad_missing_column(corridor, tmp_path):
    src = corridor / "trajectories.parquet"
    (tmp_path / "bad").mkdir()
    bad = h.rewrite_parquet(src, tmp_path / "bad" / "trajectories.parquet",
                            table_fn=lambda i, t: t.drop_columns(["action"]))
    h.assert_clean_failure(_train(bad.parent, tmp_path / "run"), tmp_path / "run", str(bad), "action")


def test_bad_noisy_data_without_executed_actions(tmp_path):
    rng = np.random.default_rng(0)
    out = tmp_path / "noexec"
    with open_trajectory_writer(out) as w:
        ep = corridor_episode(0, rng)
        del ep.info["executed_actions"]
        w.write(ep)
    h.assert_clean_failure(_train(out, tmp_path / "run"), tmp_path / "run", "executed_actions")


def test_wider_encoder_option(corridor, tmp_path):
    """--channels / --feature-dim build the encoder they name, stored in the checkpoint; bad values are refused."""
    r = _train(corridor, tmp_path / "wide", "--channels", "4,8,8", "--feature-dim", "24")
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "wide" / "best.json").read_text())["config"]
    assert cfg["channels"] == [4, 8, 8] and cfg["feature_dim"] == 24
    from imaginenav_train.pointnav import PointNavRunner

    runner = PointNavRunner.from_checkpoint(tmp_path / "wide")
    assert [m.out_channels for m in runner.model.cnn if hasattr(m, "out_channels")] == [4, 8, 8]
    for bad in ("8,x", "0,8", ""):
        h.assert_clean_failure(_train(corridor, tmp_path / "run", "--channels", bad), tmp_path / "run", "--channels")


def test_bad_device_and_existing_output(corridor, tmp_path):
    h.assert_clean_failure(_train(corridor, tmp_path / "run", "--device", "tpu"), tmp_path / "run", "--device", "tpu")
    keep = tmp_path / "exists"
    keep.mkdir()
    (keep / "marker").write_text("old")
    r = _train(corridor, keep)
    assert r.exit_code == 2 and "already exists" in r.stderr and (keep / "marker").read_text() == "old"
    r = h.run_cli("train", "pointnav", "--resume", tmp_path / "nothing-here")
    assert r.exit_code == 2 and "no such run folder" in r.stderr


def test_bad_checkpoints(trained, tmp_path):
    import shutil

    import torch

    from imaginenav_train.checkpoints import save_checkpoint

    other = tmp_path / "w2i"
    save_checkpoint(other, "best", torch.nn.Linear(2, 3), {"kind": "where2imagine"})
    out = tmp_path / "ev"
    h.assert_clean_failure(h.run_cli("eval", "pointnav", "--ckpt", other, "--out", out), out,
                           "where2imagine checkpoint, not a pointnav one")
    cut = tmp_path / "cut"
    shutil.copytree(trained[0], cut, ignore=shutil.ignore_patterns("state", "last.*"))
    wfile = cut / "best.safetensors"
    wfile.write_bytes(wfile.read_bytes()[:100])
    h.assert_clean_failure(h.run_cli("eval", "pointnav", "--ckpt", cut, "--out", out), out, str(wfile), "truncated")
    from imaginenav_data.errors import UserError
    from imaginenav_train.pointnav import PointNavRunner

    with pytest.raises(UserError, match="not a pointnav one"):
        PointNavRunner.from_checkpoint(other)
