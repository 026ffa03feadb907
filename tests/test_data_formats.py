"""Trajectory formats: parquet and LeRobot round trips, lerobot's own reader, foreign LeRobot keys."""

import json
import math

import numpy as np
import pytest
import test_data_helpers  # noqa: F401  (sets HF_HUB_OFFLINE / HF_DATASETS_CACHE before lerobot loads)

from imaginenav_data import poses
from imaginenav_data.schema import Episode, TrajectoryError
from imaginenav_data.synthetic import synthetic_episode
from imaginenav_data.trajectories import detect_format, list_episodes, open_trajectory_writer, read_trajectories


def _episodes(n=3, frames=14, h=24, w=32):
    eps = [synthetic_episode(i, n_frames=frames, height=h, width=w, seed=7) for i in range(n)]
    eps[1].info = {"nested": {"a": [1, 2.5, "x"]}, "demonstrator": "oracle"}
    eps[2].goal = {"type": "pointnav", "position": [1.5, -2.0]}
    eps[2].pose[3] = (1e6 + 1 / 3, -7.123456789012345, -math.pi)  # full float64 precision survives
    return eps


def _assert_same(a: Episode, b: Episode):
    assert (a.episode_id, a.scene_id, a.goal, a.success, a.info) == (b.episode_id, b.scene_id, b.goal, b.success, b.info)
    assert a.rgb.dtype == b.rgb.dtype == np.uint8 and np.array_equal(a.rgb, b.rgb)
    assert b.depth.dtype == np.float32 and np.array_equal(a.depth, b.depth)
    assert b.pose.dtype == np.float64 and np.array_equal(a.pose, b.pose)
    assert np.array_equal(a.action, b.action)


def test_parquet_round_trip(tmp_path):
    eps = _episodes()
    out = tmp_path / "traj"
    with open_trajectory_writer(out, format="parquet", fps=10, meta={"demonstrator": "test"}) as w:
        for e in eps:
            w.write(e)
    assert detect_format(out) == "parquet"
    back = list(read_trajectories(out))
    assert len(back) == len(eps)
    for a, b in zip(eps, back):
        _assert_same(a, b)
    refs = list_episodes(out)
    assert [(r.episode_id, r.scene_id, r.num_frames) for r in refs] == [(e.episode_id, e.scene_id, 14) for e in eps]
    card = json.loads((out / "card.json").read_text())
    assert card["counts"] == {"episodes": 3, "frames": 42, "scenes": 3, "successes": sum(e.success for e in eps)}
    assert card["meta"] == {"demonstrator": "test"} and card["format"] == "parquet"
    # also readable by file path
    assert len(list(read_trajectories(out / "trajectories.parquet"))) == 3


def test_writer_is_atomic(tmp_path):
    out = tmp_path / "traj"
    with pytest.raises(RuntimeError):
        with open_trajectory_writer(out) as w:
            w.write(_episodes()[0])
            raise RuntimeError("simulator crashed")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # a bad episode raises and also leaves nothing
    bad = _episodes()[0]
    bad.pose[2, 0] = np.nan
    with pytest.raises(TrajectoryError, match="frame 2: pose is NaN"):
        with open_trajectory_writer(out) as w:
            w.write(bad)
    assert list(tmp_path.iterdir()) == []
    # the folder appears only at the end
    w = open_trajectory_writer(out)
    w.write(_episodes()[0])
    assert not out.exists()
    w.close()
    assert (out / "card.json").is_file()
    with pytest.raises(FileExistsError):
        open_trajectory_writer(out)


def test_lerobot_writer_is_atomic(tmp_path):
    out = tmp_path / "lr"
    eps = _episodes()
    with pytest.raises(RuntimeError):
        with open_trajectory_writer(out, format="lerobot") as w:
            w.write(eps[0])
            raise RuntimeError("simulator crashed")
    import gc

    gc.collect()  # lerobot's writer finalises in __del__: it must not recreate anything
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(TrajectoryError, match="differs from the dataset's"):
        with open_trajectory_writer(out, format="lerobot") as w:
            w.write(eps[0])
            w.write(synthetic_episode(9, n_frames=12, height=10, width=10))
    gc.collect()
    assert list(tmp_path.iterdir()) == []


def test_lerobot_round_trip_through_lerobots_own_reader(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    eps = _episodes()
    out = tmp_path / "lr"
    with open_trajectory_writer(out, format="lerobot", fps=10, meta={"demonstrator": "test"}) as w:
        for e in eps:
            w.write(e)
    assert detect_format(out) == "lerobot"
    ds = LeRobotDataset("imaginenav/test", root=out, depth_output_unit="m")
    assert ds.num_episodes == 3 and len(ds) == 42 and ds.fps == 10
    assert ds.features["observation.images.depth"]["info"]["is_depth_map"] is True
    numeric = ds.hf_dataset.with_format(None).select_columns(["observation.state", "action", "episode_index"])[:]
    k = 0
    for e in eps:
        for t in range(e.num_frames):
            item = ds[k]
            rgb = np.clip(np.rint(item["observation.images.rgb"].permute(1, 2, 0).numpy() * 255), 0, 255).astype(np.uint8)
            assert np.array_equal(rgb, e.rgb[t])
            assert np.array_equal(item["observation.images.depth"].numpy()[0], e.depth[t])
            assert np.array_equal(np.asarray(numeric["observation.state"][k], np.float64), e.pose[t])
            assert int(numeric["action"][k]) == e.action[t]
            k += 1
    assert item["task"] == "go to point (1.50, -2.00)"
    # and our reader gives back the very same episodes, metadata included
    for a, b in zip(eps, read_trajectories(out)):
        _assert_same(a, b)
    side = [json.loads(ln) for ln in (out / "meta" / "imaginenav_episodes.jsonl").read_text().splitlines()]
    assert [s["episode_id"] for s in side] == [e.episode_id for e in eps]


def test_lerobot_video_mode_is_close_but_lossy(tmp_path):
    eps = [synthetic_episode(0, n_frames=6, height=64, width=64, seed=1)]
    out = tmp_path / "lrv"
    with open_trajectory_writer(out, format="lerobot", video=True) as w:
        w.write(eps[0])
    (b,) = list(read_trajectories(out))
    a = eps[0]
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.action, b.action) and a.info == b.info
    assert np.abs(a.rgb.astype(int) - b.rgb).mean() < 12
    assert np.abs(a.depth - b.depth).max() < 0.05 * a.depth.max()


@pytest.fixture(scope="module")
def foreign_lerobot(tmp_path_factory):
    """A LeRobot dataset that we did not write: other key names, Habitat poses, uint16 mm depth."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("foreign") / "robot"
    H, W = 12, 16
    feats = {
        "observation.images.front": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.front_depth": {"dtype": "image", "shape": (H, W, 1),
                                           "names": ["height", "width", "channels"], "info": {"is_depth_map": True}},
        "observation.odometry": {"dtype": "float64", "shape": (7,), "names": ["x", "y", "z", "qx", "qy", "qz", "qw"]},
        "observation.house": {"dtype": "int64", "shape": (1,), "names": ["house"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["v", "w"]},
    }
    ds = LeRobotDataset.create("someone/robot", fps=5, features=feats, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    expected = []
    for ep in range(3):
        floor = np.column_stack([rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5)])
        pos, quat = poses.floor_to_habitat(floor, height=0.1)
        rgb = rng.integers(0, 256, (5, H, W, 3), dtype=np.uint8)
        depth_mm = rng.integers(300, 6000, (5, H, W, 1)).astype(np.uint16)
        for t in range(5):
            ds.add_frame({"observation.images.front": rgb[t], "observation.images.front_depth": depth_mm[t],
                          "observation.odometry": np.concatenate([pos[t], quat[t]]),
                          "observation.house": np.array([10 + ep // 2]),
                          "action": np.zeros(2, np.float32), "task": "explore"})
        ds.save_episode()
        expected.append((floor, rgb, depth_mm[..., 0].astype(np.float32) / 1000.0))
    ds.finalize()
    return root, expected


def test_foreign_lerobot_with_key_options(foreign_lerobot):
    root, expected = foreign_lerobot
    eps = list(read_trajectories(root, rgb_key="observation.images.front", pose_key="observation.odometry",
                                 pose_layout="habitat", scene_key="observation.house"))
    assert [e.scene_id for e in eps] == ["10", "10", "11"]
    assert [e.episode_id for e in eps] == ["episode_0", "episode_1", "episode_2"]
    for e, (floor, rgb, depth) in zip(eps, expected):
        np.testing.assert_allclose(e.pose[:, :2], floor[:, :2], atol=1e-9)
        np.testing.assert_allclose(poses.wrap_angle(e.pose[:, 2] - floor[:, 2]), 0, atol=1e-9)
        assert np.array_equal(e.rgb, rgb)
        np.testing.assert_allclose(e.depth, depth, rtol=1e-6)  # stored in mm, read in metres
        assert e.info["action_source"] == "unavailable" and (e.action == 0).all()
        assert e.goal == {"type": "task", "text": "explore"}
    # defaults: the RGB camera and the declared depth map are found; scenes fall back to episodes
    eps = list(read_trajectories(root, pose_key="observation.odometry", pose_layout="habitat"))
    assert [e.scene_id for e in eps] == ["episode_0", "episode_1", "episode_2"]


def test_foreign_lerobot_bad_keys(foreign_lerobot):
    root, _ = foreign_lerobot
    with pytest.raises(TrajectoryError, match="missing key 'observation.state'"):
        list_episodes(root)  # default pose key absent
    with pytest.raises(TrajectoryError, match="needs 7"):
        list_episodes(root, pose_key="observation.house", pose_layout="habitat")
    with pytest.raises(TrajectoryError, match="not a discrete"):
        list_episodes(root, pose_key="observation.odometry", action_key="action")
