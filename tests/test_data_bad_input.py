"""Bad inputs through the CLI: one error line naming file/episode/frame, exit code != 0, no output."""

import gzip
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import test_data_helpers as h
from test_data_habitat_web import _episode_a, make_fixture

from imaginenav_data.schema import TrajectoryError
from imaginenav_data.synthetic import synthetic_episode
from imaginenav_data.trajectories import open_trajectory_writer, read_trajectories

N_FRAMES = 20


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    out = tmp_path_factory.mktemp("good") / "demos"
    with open_trajectory_writer(out) as w:
        for i in range(3):
            w.write(synthetic_episode(i, n_frames=N_FRAMES, height=16, width=16, seed=2))
    return out / "trajectories.parquet"


def _bad_copy(good, tmp_path, **kw):
    d = tmp_path / "bad"
    d.mkdir()
    return h.rewrite_parquet(good, d / "trajectories.parquet", **kw)


def _build_fails(tmp_path, src, *needles, extra=()):
    out = tmp_path / "out"
    r = h.run_cli("build-dataset", src, "--out", out, *extra)
    return h.assert_clean_failure(r, out, *needles)


def test_the_good_file_builds(good, tmp_path):
    r = h.run_cli("build-dataset", good, "--out", tmp_path / "ok")
    assert r.exit_code == 0, r.output


def test_missing_column(good, tmp_path):
    bad = _bad_copy(good, tmp_path, table_fn=lambda i, t: t.drop_columns(["depth"]))
    _build_fails(tmp_path, bad.parent, str(bad), "missing column(s) depth")


def test_missing_key_in_lerobot_input(tmp_path):
    out = tmp_path / "lr"
    with open_trajectory_writer(out, format="lerobot") as w:
        w.write(synthetic_episode(0, n_frames=12, height=8, width=8))
    _build_fails(tmp_path, out, str(out), "missing key 'observation.images.left'", extra=("--rgb-key",
                                                                                         "observation.images.left"))


def test_mismatched_lengths_in_parquet(good, tmp_path):
    def meta(md):
        eps = h.episodes_meta(md)
        eps[1]["num_frames"] = N_FRAMES + 5
        md[b"imaginenav.episodes"] = json.dumps(eps).encode()

    bad = _bad_copy(good, tmp_path, meta_fn=meta)
    _build_fails(tmp_path, bad, str(bad), "episode 'synth_00001'", "mismatched lengths")


def test_mismatched_lengths_in_habitat_frames(tmp_path):
    demos, frames = make_fixture(tmp_path, [_episode_a()], frames_per_episode=4)  # needs 6 frames
    _build_fails(tmp_path, demos, "abcScene/7/rgb", "episode 'abcScene:7'", "frame 4", "mismatched lengths",
                 extra=("--habitat-frames", frames))


def test_nan_pose(good, tmp_path):
    def table(i, t):
        if i != 2:
            return t
        x = t.column("x").to_numpy().copy()
        x[7] = np.nan
        return h.replace_column(t, "x", x)

    bad = _bad_copy(good, tmp_path, table_fn=table)
    _build_fails(tmp_path, bad, str(bad), "episode 'synth_00002'", "frame 7", "pose is NaN or infinite")


def test_infinite_pose_in_habitat_replay(tmp_path):
    ep = _episode_a()
    ep["reference_replay"][3]["agent_state"]["position"][0] = float("inf")
    demos, frames = make_fixture(tmp_path, [ep])
    _build_fails(tmp_path, demos, "abcScene.json.gz", "frame 3", "NaN or infinite", extra=("--habitat-frames", frames))


def test_non_monotonic_frame_indices(good, tmp_path):
    def table(i, t):
        if i != 0:
            return t
        f = t.column("frame_index").to_numpy().copy()
        f[4], f[5] = f[5], f[4]
        return h.replace_column(t, "frame_index", f)

    bad = _bad_copy(good, tmp_path, table_fn=table)
    _build_fails(tmp_path, bad, str(bad), "episode 'synth_00000'", "frame 4", "non-monotonic frame indices")


def test_unreadable_image(good, tmp_path):
    def table(i, t):
        if i != 1:
            return t
        return h.replace_column(t, "rgb", [b"\x89PNG garbage"] * t.num_rows)

    bad = _bad_copy(good, tmp_path, table_fn=table)
    line = _build_fails(tmp_path, bad, str(bad), "episode 'synth_00001'", "frame ", "unreadable image")
    # the reader names the very first frame
    with pytest.raises(TrajectoryError, match=r"synth_00001'?, frame 0: unreadable image"):
        list(read_trajectories(bad))
    assert line


def test_empty_episode(tmp_path):
    ep = _episode_a()
    ep["reference_replay"] = []
    demos, frames = make_fixture(tmp_path, [ep])
    _build_fails(tmp_path, demos, "abcScene.json.gz", "episode 'abcScene:7'", "empty episode",
                 extra=("--habitat-frames", frames))


def test_empty_parquet_row_group(good, tmp_path):
    def table(i, t):
        return t.slice(0, 0) if i == 1 else t

    def meta(md):
        eps = h.episodes_meta(md)
        eps[1]["num_frames"] = 0
        md[b"imaginenav.episodes"] = json.dumps(eps).encode()

    bad = _bad_copy(good, tmp_path, table_fn=table, meta_fn=meta)
    if pq.ParquetFile(bad).num_row_groups != 3:  # pyarrow may not write an empty row group
        pytest.skip("pyarrow wrote no empty row group")
    _build_fails(tmp_path, bad, str(bad), "episode 'synth_00001'", "empty episode")


@pytest.mark.parametrize("kind", ["folder", "parquet", "text"])
def test_unknown_format(tmp_path, kind):
    if kind == "folder":
        src = tmp_path / "stuff"
        src.mkdir()
        (src / "notes.txt").write_text("hello")
        needle = "unknown input format"
    elif kind == "parquet":
        src = tmp_path / "other.parquet"
        pq.write_table(pa.table({"a": [1, 2]}), src)
        needle = "not an imaginenav trajectory parquet"
    else:
        src = tmp_path / "data.csv"
        src.write_text("a,b\n")
        needle = "unknown input format"
    _build_fails(tmp_path, src, str(src), needle)


def test_missing_input_and_bad_options(good, tmp_path):
    _build_fails(tmp_path, tmp_path / "nope", f"{tmp_path / 'nope'}: no such file or folder")
    _build_fails(tmp_path, good, "--depth-range", extra=("--depth-range", "5,1"))
    _build_fails(tmp_path, good, "--image-size", extra=("--image-size", "big"))
    _build_fails(tmp_path, good, "--val-fraction", extra=("--val-fraction", "1.5"))
    demos, _ = make_fixture(tmp_path, [_episode_a()])
    _build_fails(tmp_path, demos, "--habitat-frames")


def test_corrupt_habitat_json(tmp_path):
    d = tmp_path / "demos"
    d.mkdir()
    with gzip.open(d / "x.json.gz", "wt") as f:
        f.write('{"episodes": [')
    _build_fails(tmp_path, d, str(d / "x.json.gz"), "unreadable Habitat-Web episode file",
                 extra=("--habitat-frames", tmp_path))


def test_skip_bad_episodes_lists_them_in_the_card(good, tmp_path):
    def table(i, t):
        if i != 1:
            return t
        y = t.column("yaw").to_numpy().copy()
        y[3] = np.inf
        return h.replace_column(t, "yaw", y)

    bad = _bad_copy(good, tmp_path, table_fn=table)
    out = tmp_path / "out"
    r = h.run_cli("build-dataset", bad, "--out", out, "--skip-bad-episodes", "--val-fraction", "0")
    assert r.exit_code == 0, r.output
    card = json.loads((out / "card.json").read_text())
    assert card["counts"]["episodes_skipped"] == 1 and card["counts"]["episodes_read"] == 2
    (sk,) = card["skipped"]
    assert sk["episode_id"] == "synth_00001" and "frame 3: pose is NaN or infinite" in sk["reason"]
    assert card["counts"]["frames_read"] == 2 * N_FRAMES
