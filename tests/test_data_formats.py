"""Trajectory formats: parquet and LeRobot round trips, lerobot's own reader, foreign LeRobot keys."""

import json
import math
import os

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
    assert ((a.episode_id, a.scene_id, a.goal, a.success, a.info)
            == (b.episode_id, b.scene_id, b.goal, b.success, b.info))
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
            rgb = np.clip(np.rint(item["observation.images.rgb"].permute(1, 2, 0).numpy() * 255), 0, 255)
            rgb = rgb.astype(np.uint8)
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


# ------------------------------------------------------------------ LeRobot: bytes, errors, keys

_DETERMINISM_SCRIPT = """
import sys
from imaginenav_data.pairs import BuildOptions, build_pair_dataset
from imaginenav_data.synthetic import synthetic_episode
from imaginenav_data.trajectories import open_trajectory_writer
with open_trajectory_writer("traj", format="lerobot", meta={"camera": {"hfov_deg": 79.0}}) as w:
    for i in range(3):
        w.write(synthetic_episode(i, n_frames=16, height=12, width=12, seed=1, scenes=3))
build_pair_dataset("traj", "pairs", BuildOptions(format="lerobot", val_fraction=0.34), progress=False)
"""


def test_lerobot_outputs_are_byte_deterministic(tmp_path):
    """Trajectory writer and build-dataset --format lerobot, in two interpreters with different
    PYTHONHASHSEEDs (and different temporary folder names): every file but card.json is identical."""
    import subprocess
    import sys

    procs = []
    for k in (1, 2):
        d = tmp_path / f"run{k}"
        d.mkdir()
        env = {**os.environ, "PYTHONHASHSEED": str(k), "HF_DATASETS_CACHE": str(tmp_path / f"cache{k}")}
        procs.append(subprocess.Popen([sys.executable, "-c", _DETERMINISM_SCRIPT], cwd=d, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    a, b = tmp_path / "run1", tmp_path / "run2"
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    data = [f for f in files if f.suffix == ".parquet" and "data" in f.parts]
    assert len(data) == 3  # traj + pairs train/val
    differ = [str(f) for f in files if (a / f).read_bytes() != (b / f).read_bytes()]
    assert set(differ) <= {"pairs/card.json", "traj/card.json"}, differ
    for card in ("pairs/card.json", "traj/card.json"):  # cards differ by when and how fast only
        ca, cb = (json.loads((r / card).read_text()) for r in (a, b))
        for c in (ca, cb):
            c.pop("created_utc"), c.pop("timing", None)
            ((c.get("input") or {}).get("card") or {}).pop("created_utc", None)
        assert ca == cb
    import pyarrow.parquet as pq

    hf = json.loads(pq.read_metadata(a / data[0]).metadata[b"huggingface"])
    assert "fingerprint" not in hf and "features" in hf["info"]
    # still loads through lerobot, content intact
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("x/traj", root=a / "traj", depth_output_unit="m")
    e = synthetic_episode(0, n_frames=16, height=12, width=12, seed=1, scenes=3)
    assert len(ds) == 48
    assert np.array_equal(np.asarray(ds.hf_dataset.with_format(None)[3]["observation.state"]), e.pose[3])
    stats = json.loads((a / "traj" / "meta" / "stats.json").read_text())
    assert list(stats) == sorted(stats)


@pytest.fixture(scope="module")
def small_lerobot(tmp_path_factory):
    out = tmp_path_factory.mktemp("lr") / "lr"
    with open_trajectory_writer(out, format="lerobot") as w:
        for i in range(2):
            w.write(synthetic_episode(i, n_frames=14, height=8, width=8, seed=4))
    return out


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_lerobot_truncated_data_file_and_undeclared_key_are_named(small_lerobot, tmp_path):
    import test_data_helpers as h

    bad = _copy(small_lerobot, tmp_path / "trunc")
    (f,) = sorted((bad / "data").rglob("*.parquet"))
    f.write_bytes(f.read_bytes()[:3000])
    out = tmp_path / "out"
    h.assert_clean_failure(h.run_cli("build-dataset", bad, "--out", out), out, str(f), "corrupt or truncated parquet")

    bad = _copy(small_lerobot, tmp_path / "nostate")
    info = json.loads((bad / "meta" / "info.json").read_text())
    del info["features"]["observation.state"]
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    h.assert_clean_failure(h.run_cli("build-dataset", bad, "--out", out), out, str(bad / "meta" / "info.json"),
                           "does not declare 'observation.state'")


def test_lerobot_load_failure_is_one_line_without_library_logging(small_lerobot, tmp_path):
    """info.json declares the float64 state as int64: lerobot's `datasets` logs the failed cast
    (two multi-line log records) before raising; the user sees our one line only."""
    import test_data_helpers as h

    bad = _copy(small_lerobot, tmp_path / "badtype")
    info = json.loads((bad / "meta" / "info.json").read_text())
    info["features"]["observation.state"]["dtype"] = "int64"
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    out = tmp_path / "out"
    r = h.cli_subprocess("build-dataset", bad, "--out", out, env={"HF_DATASETS_CACHE": str(tmp_path / "cache")})
    h.assert_clean_failure_lines(r.stderr, r.returncode, out, f"{bad}: cannot open as a LeRobot dataset",
                                 "converting to int64")


def test_pose_layout_on_our_own_lerobot_data(small_lerobot, tmp_path):
    import test_data_helpers as h

    from imaginenav_data.errors import UserError

    out = tmp_path / "out"
    h.assert_clean_failure(h.run_cli("build-dataset", small_lerobot, "--out", out, "--pose-layout", "habitat"), out,
                           "--pose-layout habitat conflicts with this dataset's own layout 'xy_yaw'")
    # the layout it has is fine, and so is leaving it out
    assert len(list_episodes(small_lerobot, pose_layout="xy_yaw")) == 2
    assert len(list_episodes(small_lerobot)) == 2
    # with --pose-key naming our own pose key the layout still applies (and still conflicts)
    with pytest.raises(UserError, match="conflicts"):
        list_episodes(small_lerobot, pose_key="observation.state", pose_layout="habitat")


def test_pose_layout_that_does_not_fit_the_state(foreign_lerobot):
    root, expected = foreign_lerobot
    from imaginenav_data.errors import UserError

    # the odometry is named x, y, z, qx, qy, qz, qw: habitat is picked without --pose-layout ...
    eps = list(read_trajectories(root, rgb_key="observation.images.front", pose_key="observation.odometry"))
    np.testing.assert_allclose(eps[0].pose[:, :2], expected[0][0][:, :2], atol=1e-9)
    # ... and an explicit xy_yaw that would read z as the heading is refused
    with pytest.raises(UserError, match="--pose-layout xy_yaw does not fit 'observation.odometry'"):
        list_episodes(root, pose_key="observation.odometry", pose_layout="xy_yaw")
    with pytest.raises(TrajectoryError, match="has 1 values, --pose-layout habitat needs 7"):
        list_episodes(root, pose_key="observation.house", pose_layout="habitat")


def test_read_options_extend_lerobot_keys():
    import dataclasses

    from imaginenav_data.lerobot_trajectories import LeRobotKeys
    from imaginenav_data.trajectories import ReadOptions

    names = [f.name for f in dataclasses.fields(LeRobotKeys)]
    assert [f.name for f in dataclasses.fields(ReadOptions)] == [*names, "format", "habitat_frames"]
    opts = ReadOptions(format="lerobot", rgb_key="a", pose_layout="habitat", habitat_frames="f")
    assert opts.lerobot_keys() == LeRobotKeys(rgb_key="a", pose_layout="habitat")
    assert ReadOptions().pose_layout is None  # auto: ours, else by state names, else xy_yaw
