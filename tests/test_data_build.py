"""``imaginenav build-dataset`` end to end: outputs, card, determinism, LeRobot pair output."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import test_data_helpers as h

from imaginenav_data.encoding import decode_png_rgb
from imaginenav_data.pair_datasets import read_pair_table
from imaginenav_data.synthetic import synthetic_episode
from imaginenav_data.trajectories import open_trajectory_writer, read_trajectories

N_EPISODES, N_FRAMES = 6, 30


@pytest.fixture(scope="module")
def trajectories(tmp_path_factory):
    out = tmp_path_factory.mktemp("traj") / "demos"
    with open_trajectory_writer(out, format="parquet", meta={"demonstrator": "synthetic"}) as w:
        for i in range(N_EPISODES):
            w.write(synthetic_episode(i, n_frames=N_FRAMES, height=32, width=40, seed=3, scenes=4))
    return out


def _build(src, out, *extra):
    r = h.run_cli("build-dataset", src, "--out", out, "--val-fraction", "0.25", *extra)
    assert r.exit_code == 0, r.output
    return json.loads((out / "card.json").read_text())


def test_build_parquet_outputs_and_card(trajectories, tmp_path):
    out = tmp_path / "pairs"
    card = _build(trajectories, out, "--examples", "3")
    for name in ("card.json", "target_distribution.png", "examples.png", "train/pairs.parquet", "val/pairs.parquet"):
        assert (out / name).is_file(), name
    c = card["counts"]
    assert c["frames_read"] == N_EPISODES * N_FRAMES and c["episodes_read"] == N_EPISODES
    assert c["dropped_horizon"] == N_EPISODES * 11
    assert c["dropped_displacement"] == 0  # the displacement filter is off by default
    assert (c["dropped_horizon"] + c["dropped_depth"] + c["dropped_dtheta"] + c["dropped_displacement"]
            + c["kept_total"] == c["frames_read"])
    assert c["kept"]["train"] + c["kept"]["val"] == c["kept_total"] > 0
    assert card["filter_order"] == ["horizon", "depth", "dtheta", "displacement"]
    assert card["config"]["pair_rule"]["depth_range"] == [0.5, 5.0] and card["config"]["pair_rule"]["horizon"] == 11
    assert card["toolkit_version"] and card["artifact"] == "where2imagine-pairs"
    # scenes: 4 in total, 1 in val, none in both
    tr, va = card["splits"]["train"]["scenes"], card["splits"]["val"]["scenes"]
    assert len(va) == 1 and len(tr) == 3 and not set(tr) & set(va)

    train = read_pair_table(out / "train")
    val = read_pair_table(out / "val")
    assert train.num_rows == c["kept"]["train"] and val.num_rows == c["kept"]["val"]
    assert set(train.column("scene_id").to_pylist()).isdisjoint(val.column("scene_id").to_pylist())
    assert train.column("pair_index").to_pylist() == list(range(train.num_rows))
    # targets recomputed from the trajectories, and the stats are over the train split
    eps = {e.episode_id: e for e in read_trajectories(trajectories)}
    from imaginenav_data.poses import relative_pose

    rows = train.to_pylist()
    for r in rows[:20]:
        e = eps[r["episode_id"]]
        t = r["frame_index"]
        assert r["target_frame_index"] == t + 11
        np.testing.assert_allclose([r["dx"], r["dy"], r["dtheta"]], relative_pose(e.pose[t], e.pose[t + 11]), atol=1e-6)
        assert abs(r["dtheta"]) <= np.radians(30) + 1e-6 and r["mean_depth"] >= 0.3
        assert np.array_equal(decode_png_rgb(r["rgb"]), e.rgb[t])  # no resize: the frame itself
    tgt = np.array([[r["dx"], r["dy"], r["dtheta"]] for r in rows], np.float64)
    st = card["target_stats"]
    assert st["count"] == len(rows) and st["names"] == ["dx", "dy", "dtheta"]
    np.testing.assert_allclose(st["mean"], tgt.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st["std"], tgt.std(0), rtol=1e-9, atol=1e-12)


def test_same_seed_same_bytes(trajectories, tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    _build(trajectories, a, "--seed", "5", "--image-size", "24x16")
    _build(trajectories, b, "--seed", "5", "--image-size", "24x16", "-j", "2")  # workers don't change bytes
    for split in ("train", "val"):
        assert (a / split / "pairs.parquet").read_bytes() == (b / split / "pairs.parquet").read_bytes()
    t = read_pair_table(a / "train")
    assert set(t.column("width").to_pylist()) == {24} and set(t.column("height").to_pylist()) == {16}
    assert set(t.column("src_width").to_pylist()) == {40}
    md = pq.read_metadata(a / "train" / "pairs.parquet").metadata
    assert b"created_utc" not in md[b"imaginenav.pairs"]  # no timestamps inside data files
    c = tmp_path / "c"
    card_c = _build(trajectories, c, "--seed", "6", "--image-size", "24x16")
    card_a = json.loads((a / "card.json").read_text())
    assert card_c["counts"]["kept_total"] == card_a["counts"]["kept_total"]


def test_overwrite(trajectories, tmp_path):
    out = tmp_path / "pairs"
    _build(trajectories, out)
    r = h.run_cli("build-dataset", trajectories, "--out", out)
    h.assert_clean_failure(r, tmp_path / "never", "already exists", str(out))
    _build(trajectories, out, "--overwrite", "--horizon", "5")
    assert json.loads((out / "card.json").read_text())["config"]["pair_rule"]["horizon"] == 5


def test_lerobot_pair_output_loads_as_lerobot_dataset(trajectories, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    pq_out, lr_out = tmp_path / "pq", tmp_path / "lr"
    _build(trajectories, pq_out)
    card = _build(trajectories, lr_out, "--format", "lerobot")
    ref = read_pair_table(pq_out / "train")
    ds = LeRobotDataset("imaginenav/pairs", root=lr_out / "train")
    assert len(ds) == ref.num_rows == card["counts"]["kept"]["train"]
    side = [json.loads(ln) for ln in (lr_out / "train" / "meta" / "imaginenav_episodes.jsonl").read_text().splitlines()]
    assert sum(s["num_pairs"] for s in side) == len(ds)
    for i in (0, len(ds) // 2, len(ds) - 1):
        item = ds[i]
        want = np.array([ref.column(k)[i].as_py() for k in ("dx", "dy", "dtheta")], np.float32)
        assert item["action"].shape == (3,)
        np.testing.assert_array_equal(item["action"].numpy(), want)
        img = np.rint(item["observation.images.rgb"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        assert np.array_equal(img, decode_png_rgb(ref.column("rgb")[i].as_py()))
        assert int(item["source.frame_index"]) == ref.column("frame_index")[i].as_py()
        assert side[int(item["episode_index"])]["episode_id"] == ref.column("episode_id")[i].as_py()


def test_build_from_lerobot_trajectories_matches_parquet(trajectories, tmp_path):
    lr = tmp_path / "lr_traj"
    with open_trajectory_writer(lr, format="lerobot") as w:
        for e in read_trajectories(trajectories):
            w.write(e)
    a, b = tmp_path / "from_pq", tmp_path / "from_lr"
    _build(trajectories, a)
    _build(lr, b)
    for split in ("train", "val"):
        ta, tb = read_pair_table(a / split), read_pair_table(b / split)
        for col in ("episode_id", "frame_index", "dx", "dy", "dtheta", "mean_depth"):
            assert ta.column(col).to_pylist() == tb.column(col).to_pylist(), col
        ra, rb = ta.column("rgb").to_pylist(), tb.column("rgb").to_pylist()
        assert all(np.array_equal(decode_png_rgb(x), decode_png_rgb(y)) for x, y in zip(ra, rb))


def test_camera_comes_from_the_input_or_the_options(tmp_path):
    src = tmp_path / "cam"
    cam = {"hfov_deg": 90.0, "height_m": 1.25, "depth_range_m": [0.5, 5.0]}
    with open_trajectory_writer(src, meta={"camera": cam}) as w:  # what collect-demos writes
        for i in range(2):
            w.write(synthetic_episode(i, n_frames=20, height=16, width=16, seed=3))
    card = _build(src, tmp_path / "a")
    c = card["camera"]
    assert (c["hfov_deg"], c["height_m"], c["pitch_deg"]) == (90.0, 1.25, 0.0)
    assert c["source"]["hfov_deg"].startswith(f"input: {src / 'trajectories.parquet'}")
    assert card["config"]["camera"]["hfov_deg"] == 90.0  # also inside the data files' config
    md = json.loads(pq.read_metadata(tmp_path / "a" / "train" / "pairs.parquet").metadata[b"imaginenav.pairs"])
    assert md["camera"]["height_m"] == 1.25
    # options win, and the input's own record stays visible
    c = _build(src, tmp_path / "b", "--hfov", "70", "--camera-height", "1.0")["camera"]
    assert (c["hfov_deg"], c["height_m"]) == (70.0, 1.0) and c["input_camera"] == {"hfov_deg": 90.0, "height_m": 1.25}
    assert c["source"] == {"hfov_deg": "option --hfov", "height_m": "option --camera-height"}
    # no record: the defaults, said so
    c = _build(trajectories_without_camera(tmp_path), tmp_path / "c")["camera"]
    assert (c["hfov_deg"], c["height_m"]) == (79.0, 0.88) and c["source"]["hfov_deg"].startswith("default")
    # a bad record names the file
    bad = tmp_path / "badcam"
    with open_trajectory_writer(bad, meta={"camera": {"hfov_deg": "wide"}}) as w:
        w.write(synthetic_episode(0, n_frames=20, height=16, width=16, seed=3))
    h.assert_clean_failure(h.run_cli("build-dataset", bad, "--out", tmp_path / "d"), tmp_path / "d",
                           str(bad / "trajectories.parquet"), "hfov_deg")
    # our LeRobot trajectories: meta/imaginenav.json
    lr = tmp_path / "lr"
    with open_trajectory_writer(lr, format="lerobot", meta={"camera": cam}) as w:
        w.write(synthetic_episode(0, n_frames=20, height=16, width=16, seed=3))
    c = _build(lr, tmp_path / "e")["camera"]
    assert c["height_m"] == 1.25 and "meta/imaginenav.json" in c["source"]["height_m"]


def trajectories_without_camera(tmp_path):
    src = tmp_path / "nocam"
    with open_trajectory_writer(src) as w:
        w.write(synthetic_episode(0, n_frames=20, height=16, width=16, seed=3))
    return src


def test_min_displacement_is_counted_in_the_card(tmp_path):
    from imaginenav_data.schema import Episode

    # one look-around episode: 12 frames turning left on the spot, then 12 walking
    base = synthetic_episode(0, n_frames=24, height=8, width=8, seed=0)
    yaw = np.concatenate([np.radians(30.0 * np.arange(12)), np.full(12, np.radians(330.0))])
    step = 0.25 * np.concatenate([np.zeros(12), np.arange(1, 13)])
    pose = np.column_stack([step * np.cos(yaw[-1]), step * np.sin(yaw[-1]), yaw])
    ep = Episode.from_arrays("look", "s0", base.rgb, np.full((24, 8, 8), 4.0, np.float32), pose, base.action)
    src = tmp_path / "look"
    with open_trajectory_writer(src) as w:
        w.write(ep)
    a = _build(src, tmp_path / "a", "--val-fraction", "0")["counts"]
    b = _build(src, tmp_path / "b", "--val-fraction", "0", "--min-displacement", "0.05")
    assert (a["kept_total"], a["dropped_displacement"]) == (4, 0)
    assert (b["counts"]["kept_total"], b["counts"]["dropped_displacement"]) == (3, 1)
    assert b["config"]["pair_rule"]["min_displacement_m"] == 0.05
    assert b["counts"]["by_split"]["train"]["dropped_displacement"] == 1
