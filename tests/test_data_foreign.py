"""Data a new user brings (issue 6): a LeRobot robot log written with lerobot's own API.

The fixture is what a robot team records: ``observation.images.front`` 96x128 RGB, a declared
depth map ``observation.depth``, ``observation.state`` = [x, y, yaw, v, omega] at 10 Hz, a
continuous ``action`` (v, omega), a string ``scene`` per frame and the task text as LeRobot's
``task``; besides it two other pose encodings of the same motion: a z-up (ROS REP-103) position +
quaternion and a state with the yaw in degrees at index 4.

Each episode drives 20 frames straight at 0.05 m/frame, turns left 6 x 10 degrees on the spot,
then drives 13 frames straight, so its keyframes (>= 0.25 m or >= 30 degrees since the last) are
known by hand: 0, 5, 10, 15, 20, 23, 26, 31, 36.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import test_data_helpers as h

from imaginenav_data import encoding, poses
from imaginenav_data.pair_datasets import PAIR_SCHEMA, read_pair_table
from imaginenav_data.pair_rule import PairOptions, select_pairs
from imaginenav_data.schema import TrajectoryError
from imaginenav_data.trajectories import list_episodes, read_trajectories

H, W = 96, 128
N = 40
SCENES = ["lab_a", "lab_a", "lab_b", "lab_b"]
KEYFRAMES = [0, 5, 10, 15, 20, 23, 26, 31, 36]


def robot_path(x0=0.0, y0=0.0, yaw0=0.0):
    """(N, 3) floor poses of one episode (see the module docstring)."""
    out = [(x0, y0, yaw0)]
    x, y, yaw = x0, y0, yaw0
    for i in range(1, N):
        if i <= 20 or i >= 27:
            x, y = x + 0.05 * math.cos(yaw), y + 0.05 * math.sin(yaw)
        else:
            yaw += math.radians(10)
        out.append((x, y, yaw))
    return np.array(out)


def zup_quaternion(yaw):
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


@pytest.fixture(scope="module")
def robot_log(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("robot") / "lab_log"
    feats = {
        "observation.images.front": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.depth": {"dtype": "image", "shape": (H, W, 1), "names": ["height", "width", "channels"],
                              "info": {"is_depth_map": True}},
        "observation.state": {"dtype": "float64", "shape": (5,), "names": ["x", "y", "yaw", "v", "omega"]},
        "observation.odom_zup": {"dtype": "float64", "shape": (7,), "names": ["x", "y", "z", "qx", "qy", "qz", "qw"]},
        "observation.odom_deg": {"dtype": "float64", "shape": (5,), "names": ["v", "px", "py", "omega", "heading"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["v", "omega"]},
        "scene": {"dtype": "string", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("lab/robot_log", fps=10, features=feats, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    truth = []
    for e, scene in enumerate(SCENES):
        pose = robot_path(x0=float(e), y0=-1.0, yaw0=0.3 * e)
        rgb = rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8)
        depth = rng.uniform(2.0, 4.0, (N, H, W, 1)).astype(np.float32)
        q = zup_quaternion(pose[:, 2])
        for t in range(N):
            ds.add_frame({
                "observation.images.front": rgb[t],
                "observation.depth": depth[t],
                "observation.state": np.array([pose[t, 0], pose[t, 1], pose[t, 2], 0.5, 0.0]),
                "observation.odom_zup": np.concatenate([[pose[t, 0], pose[t, 1], 0.05], q[t]]),
                "observation.odom_deg": np.array([0.5, pose[t, 0], pose[t, 1], 0.0, math.degrees(pose[t, 2])]),
                "action": np.array([0.5, 0.0], np.float32),
                "scene": scene,
                "task": f"explore {scene}",
            })
        ds.save_episode()
        truth.append((pose, rgb))
    ds.finalize()
    return root, truth


def _card(out):
    return json.loads((out / "card.json").read_text())


# ----------------------------------------------------------------- silent wrong data


def test_task_text_is_kept_in_lerobot_output(robot_log, tmp_path):
    root, _ = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--format", "lerobot", "--scene-key", "scene",
                  "--horizon", "2", "--resample", "steps", "--examples", "0", "--with-target-image")
    assert r.exit_code == 0, r.output
    tasks = set()
    for split in ("train", "val"):
        t = pq.read_table(out / split / "meta" / "tasks.parquet").to_pandas()
        tasks |= set(t.index.tolist())
        feats = json.loads((out / split / "meta" / "info.json").read_text())["features"]
        assert feats["observation.images.target_rgb"]["shape"] == feats["observation.images.rgb"]["shape"]
    assert tasks == {"explore lab_a", "explore lab_b"}


def test_a_depth_map_is_refused_as_rgb(robot_log, tmp_path):
    root, _ = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--rgb-key", "observation.depth")
    line = h.assert_clean_failure(r, out, "--rgb-key 'observation.depth'", "depth map", "observation.images.front")
    assert "not an RGB camera" in line


def test_an_rgb_camera_is_refused_as_depth(robot_log, tmp_path):
    root, _ = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--depth-key", "observation.images.front")
    h.assert_clean_failure(r, out, "--depth-key 'observation.images.front'", "is an RGB camera",
                           "not a depth map", "observation.depth")


def test_missing_key_lists_only_features_a_user_can_pick(robot_log, tmp_path):
    root, _ = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--pose-key", "observation.odometry")
    line = h.assert_clean_failure(r, out, "missing key 'observation.odometry'", "observation.state", "scene")
    listed = line.split("available: ")[1]
    for internal in ("timestamp", "frame_index", "episode_index", "task_index"):
        assert internal not in listed.split(", "), line
    assert "index" not in listed.split(", ")


# ----------------------------------------------------------------- pose layouts


def test_zup_ros_pose_is_detected_and_read(robot_log):
    root, truth = robot_log
    refs = list_episodes(root, pose_key="observation.odom_zup", scene_key="scene")
    assert len(refs) == 4
    eps = list(read_trajectories(root, pose_key="observation.odom_zup", scene_key="scene"))
    for e, (pose, _) in zip(eps, truth):
        np.testing.assert_allclose(e.pose[:, :2], pose[:, :2], atol=1e-9)
        np.testing.assert_allclose(poses.wrap_angle(e.pose[:, 2] - pose[:, 2]), 0, atol=1e-9)
    # the same state forced to Habitat's frame: the error says which layout fits and lists them
    with pytest.raises(TrajectoryError, match="pass --pose-layout xyz_quat_zup; layouts: xy_yaw"):
        list(read_trajectories(root, pose_key="observation.odom_zup", pose_layout="habitat"))


def test_yaw_in_degrees_at_any_index(robot_log):
    root, truth = robot_log
    eps = list(read_trajectories(root, pose_key="observation.odom_deg", pose_layout="xy_yaw",
                                 pose_index=(1, 2, 4), yaw_unit="deg"))
    for e, (pose, _) in zip(eps, truth):
        np.testing.assert_allclose(e.pose[:, :2], pose[:, :2], atol=1e-9)
        np.testing.assert_allclose(poses.wrap_angle(e.pose[:, 2] - pose[:, 2]), 0, atol=1e-9)
    with pytest.raises(TrajectoryError, match="needs 6 .*layouts: xy_yaw"):
        list_episodes(root, pose_key="observation.odom_deg", pose_index=(1, 2, 5))


def test_unknown_pose_layout_lists_the_layouts(robot_log, tmp_path):
    root, _ = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--pose-layout", "xyz_quat_zup")  # 5 values: too short
    h.assert_clean_failure(r, out, "needs 7", "xy_yaw", "habitat", "xyz_quat_zup")


# ----------------------------------------------------------------- horizon for continuous logs


def test_resample_steps_counts_the_horizon_in_keyframes(robot_log, tmp_path):
    root, truth = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--scene-key", "scene", "--horizon", "2",
                  "--resample", "steps", "--val-fraction", "0.5", "--examples", "0")
    assert r.exit_code == 0, r.output
    card = _card(out)
    rule = card["config"]["pair_rule"]
    assert rule["resample"] == {"mode": "steps", "step_distance_m": 0.25, "step_turn_deg": 30.0}
    assert rule["horizon_unit"].startswith("keyframes: T = 2 keyframes")
    c = card["counts"]
    # per episode: 9 keyframes, 2 without a target, 15->23 (30 deg) kept, 20->26 (60 deg) dropped
    assert c["dropped_resample"] == 4 * (N - 9) and c["dropped_horizon"] == 4 * 2 and c["dropped_dtheta"] == 4
    assert card["filter_order"][0] == "resample"
    t = pq.read_table(out / "train" / "pairs.parquet").to_pandas()
    for _, g in t.groupby("episode_id"):
        assert g["frame_index"].tolist() == [0, 5, 10, 15, 23, 26]
        assert g["target_frame_index"].tolist() == [10, 15, 20, 23, 31, 36]
    ep = int(t["episode_id"].iloc[0].split("_")[1])
    pose = truth[ep][0]
    row = t[t["episode_id"] == f"episode_{ep}"].iloc[3]  # 15 -> 23: 0.25 m forward, then 30 deg on the spot
    np.testing.assert_allclose([row.dx, row.dy, row.dtheta], poses.relative_pose(pose[15], pose[23]), atol=1e-6)
    # thresholds are options
    cfg = PairOptions(horizon=1, resample="steps", step_distance_m=0.5, step_turn_deg=60, max_dtheta_deg=180)
    sel = select_pairs(pose, np.full((N, 2, 2), 3.0, np.float32), cfg)
    assert sel.frames.tolist() == [0, 10, 20, 26] and sel.target_frames.tolist() == [10, 20, 26, 36]


def test_horizon_in_metres(robot_log):
    _, truth = robot_log
    pose = truth[0][0]
    sel = select_pairs(pose, np.full((N, 2, 2), 3.0, np.float32),
                       PairOptions(horizon_m=1.0, max_dtheta_deg=180).check())
    assert sel.frames.tolist() == list(range(14))
    assert sel.target_frames.tolist() == [20] + list(range(27, 40))
    assert sel.counts["dropped_horizon"] == N - 14
    assert PairOptions(horizon_m=1.0).as_dict()["horizon_unit"].startswith("metres")
    with pytest.raises(Exception, match="pass one"):
        PairOptions(horizon_m=1.0, resample="steps").check()


# ----------------------------------------------------------------- target images, resize


def test_with_target_image_stores_o_t_plus_T(robot_log, tmp_path):
    root, truth = robot_log
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", root, "--out", out, "--scene-key", "scene", "--horizon", "3",
                  "--with-target-image", "--examples", "0")
    assert r.exit_code == 0, r.output
    t = read_pair_table(out / "train")
    assert t.schema.names[: len(PAIR_SCHEMA.names)] == PAIR_SCHEMA.names  # the old columns, as they were
    assert t.schema.names[-1] == "target_rgb"
    d = t.to_pydict()
    for i in (0, 7, len(d["rgb"]) - 1):
        ep = int(d["episode_id"][i].split("_")[1])
        rgb = truth[ep][1]
        assert np.array_equal(encoding.decode_png_rgb(d["rgb"][i]), rgb[d["frame_index"][i]])
        assert np.array_equal(encoding.decode_png_rgb(d["target_rgb"][i]), rgb[d["target_frame_index"][i]])
    assert _card(out)["config"]["pair_rule"]["with_target_image"] is True
    # without the option the file has exactly the old columns
    out2 = tmp_path / "plain"
    assert h.run_cli("build-dataset", root, "--out", out2, "--scene-key", "scene", "--horizon", "3",
                     "--examples", "0").exit_code == 0
    assert read_pair_table(out2 / "train").schema.names == PAIR_SCHEMA.names


def test_resize_modes_and_the_aspect_warning(robot_log, tmp_path):
    import cv2

    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    crop = encoding.resize_rgb(img, (64, 64), "crop")
    np.testing.assert_array_equal(crop, cv2.resize(img[:, 16:112], (64, 64), interpolation=cv2.INTER_AREA))
    pad = encoding.resize_rgb(img, (64, 64), "pad")
    assert (pad[:8] == 0).all() and (pad[-8:] == 0).all()
    np.testing.assert_array_equal(pad[8:56], cv2.resize(img, (64, 48), interpolation=cv2.INTER_AREA))
    assert encoding.resize_rgb(img, (64, 64)).shape == (64, 64, 3)  # stretch, as before

    root, _ = robot_log
    out = tmp_path / "stretch"
    r = h.run_cli("build-dataset", root, "--out", out, "--scene-key", "scene", "--image-size", "64",
                  "--examples", "0")
    assert r.exit_code == 0 and "changes the 128x96 camera's aspect ratio" in r.stderr, r.stderr
    out = tmp_path / "crop"
    r = h.run_cli("build-dataset", root, "--out", out, "--scene-key", "scene", "--image-size", "64",
                  "--resize", "crop")
    assert r.exit_code == 0 and "aspect ratio" not in r.stderr, r.stderr
    (stored,) = _card(out)["camera"]["stored"]
    # the crop keeps 96 of 128 columns: HFOV 79 deg over the full width -> 2 atan(tan(39.5 deg) * 0.75)
    assert stored["resize"] == "crop"
    assert stored["hfov_deg"] == pytest.approx(math.degrees(2 * math.atan(math.tan(math.radians(39.5)) * 0.75)),
                                               abs=1e-3)
    assert (out / "examples.png").is_file()


# ----------------------------------------------------------------- split warnings, inspect


def test_split_leakage_and_empty_val_warnings(robot_log, tmp_path):
    root, _ = robot_log
    r = h.run_cli("build-dataset", root, "--out", tmp_path / "a", "--examples", "0")
    assert r.exit_code == 0
    assert "imaginenav: warning:" in r.stderr and "no --scene-key" in r.stderr and "--scene-key FEATURE" in r.stderr
    assert any("no --scene-key" in w for w in _card(tmp_path / "a")["warnings"])
    r = h.run_cli("build-dataset", root, "--out", tmp_path / "b", "--scene-key", "scene", "--examples", "0")
    assert r.exit_code == 0 and "warning" not in r.stderr, r.stderr
    assert _card(tmp_path / "b")["warnings"] == []


def test_inspect_and_dry_run_print_the_plan_and_write_nothing(robot_log, tmp_path):
    root, _ = robot_log
    out = tmp_path / "real"
    assert h.run_cli("build-dataset", root, "--out", out, "--scene-key", "scene", "--horizon", "2",
                     "--resample", "steps", "--val-fraction", "0.5", "--examples", "0").exit_code == 0
    real = _card(out)["counts"]
    before = sorted(p.name for p in tmp_path.iterdir())
    r = h.run_cli("inspect", root, "--scene-key", "scene", "--horizon", "2", "--resample", "steps",
                  "--val-fraction", "0.5", "--image-size", "64", "--resize", "pad")
    assert r.exit_code == 0, r.output
    text = r.stdout
    for needle in ("rgb observation.images.front", "depth observation.depth (depth map, metres)",
                   "pose observation.state", "scene scene", "pose layout: xy_yaw at 0,1,2",
                   "HFOV 79 deg", "128x96 -> 64x64 (pad)", "keyframes: T = 2",
                   f"pairs: {real['kept_total']} of {real['frames_read']} frames",
                   f"{real['dropped_resample']} by resample", f"{real['dropped_horizon']} by horizon",
                   f"{real['dropped_dtheta']} by |dtheta|", "nothing written"):
        assert needle in text, (needle, text)
    assert "train: 1 scenes (lab_" in text and "val: 1 scenes (lab_" in text
    r = h.run_cli("build-dataset", root, "--out", tmp_path / "never", "--dry-run", "--json", "--scene-key", "scene")
    assert r.exit_code == 0
    rep = json.loads(r.stdout)
    assert rep["note"] == "dry run: nothing was written"
    assert rep["counts"]["kept_total"] > 0 and rep["splits"]["val"]["num_scenes"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_build_dataset_help_is_readable_in_80_columns():
    env = {**os.environ, "COLUMNS": "80", "PYTHONPATH": str(h.REPO_DIR)}
    code = ("import sys; sys.argv = ['imaginenav', 'build-dataset', '--help']; "
            "from imaginenav_eval.cli.app import main; main()")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    text = res.stdout
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 80
    for opt in ("--min-displacement", "--skip-bad-episodes", "--habitat-frames", "--pose-layout", "--resample",
                "--with-target-image", "--resize", "--dry-run", "--camera-height"):
        assert opt in text, opt


def test_no_library_traceback_when_opening_a_lerobot_dataset(robot_log):
    """torchcodec without FFmpeg's shared libraries logs a long traceback before lerobot falls back
    to PyAV; a user of ours never sees it (the check runs in a fresh interpreter)."""
    root, _ = robot_log
    res = h.cli_subprocess("inspect", root, "--scene-key", "scene", "--horizon", "2", "--resample", "steps")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "torchcodec" not in res.stderr, res.stderr
    assert "pose layout: xy_yaw" in res.stdout


def test_collect_demos_summary_says_one_house_and_what_it_means():
    from imaginenav_eval.demonstrators.collect import houses_text, summary_line

    s = {"episodes": 4, "frames": 300, "houses": 1, "success_rate": 1.0, "spl_mean": 0.5, "frames_per_s": 99.6}
    line = summary_line(s, "demos")
    assert "from 1 house," in line and "1 houses" not in line and "no val split" in line
    assert "from 3 houses," in summary_line({**s, "houses": 3}, "demos") and "note" not in summary_line(
        {**s, "houses": 3}, "demos")
    assert (houses_text(1), houses_text(1000)) == ("1 house", "1,000 houses")
