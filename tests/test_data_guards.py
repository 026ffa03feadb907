"""Output guards, one-line messages for bad paths and files, numeric option checks, empty splits."""

import json
import os

import numpy as np
import pytest
import test_data_helpers as h

from imaginenav_data import cards
from imaginenav_data.errors import UserError, cli_errors, first_line
from imaginenav_data.synthetic import synthetic_episode
from imaginenav_data.trajectories import open_trajectory_writer


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """4 episodes x 30 frames in 2 scenes (parquet)."""
    out = tmp_path_factory.mktemp("guards") / "d1"
    with open_trajectory_writer(out) as w:
        for i in range(4):
            w.write(synthetic_episode(i, n_frames=30, height=16, width=16, seed=1, scenes=2))
    return out


def _fails(out, *args, needles=()):
    r = h.run_cli("build-dataset", *args, "--out", out)
    return h.assert_clean_failure(r, out, *needles)


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------- OUT versus INPUT


def test_out_must_not_be_inside_or_contain_the_input(demos, tmp_path):
    before = _snapshot(demos)
    for out, why in ((demos, "is the input"), (demos / "pairs", "is inside the input"),
                     (demos.parent, "contains the input")):
        r = h.run_cli("build-dataset", demos, "--out", out, "--overwrite")
        assert r.exit_code == 2, r.output
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"imaginenav: error: {out}: --out {why}"), lines
    # a file input: its folder contains it
    r = h.run_cli("build-dataset", demos / "trajectories.parquet", "--out", demos, "--overwrite")
    assert r.exit_code == 2 and "contains the input" in r.stderr
    assert _snapshot(demos) == before  # the input is untouched
    assert not (demos / "pairs").exists()


def test_check_output_not_input_helper(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "in")
    for out in (tmp_path / "in", tmp_path / "in" / "x" / "y", tmp_path, tmp_path / "link"):
        with pytest.raises(UserError, match="--out"):
            cards.check_output_not_input(out, [tmp_path / "in"])
    cards.check_output_not_input(tmp_path / "out", [tmp_path / "in", None])  # a sibling is fine
    cards.check_output_not_input(tmp_path / "in" / "x", [tmp_path / "in"], allow_inside=True)
    with pytest.raises(UserError):
        cards.check_output_not_input(tmp_path, [tmp_path / "in"], allow_inside=True)
    # atomic_output_dir/file take the same guard
    with pytest.raises(UserError, match="is inside the input"):
        with cards.atomic_output_dir(tmp_path / "in" / "new", inputs=[tmp_path / "in"]):
            pass
    with pytest.raises(UserError, match="is the input"):
        with cards.atomic_output_file(tmp_path / "in", inputs=[tmp_path / "in"]):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "link"]


# ---------------------------------------------------------------------- paths and bad files


def test_output_paths_that_cannot_be_created(demos, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    line = _fails(afile / "sub", demos)
    assert line == f"imaginenav: error: {afile}: is a file, not a folder (cannot create {afile / 'sub'} inside it)"
    if os.path.isdir("/proc"):  # a folder nobody can create entries in
        r = h.run_cli("build-dataset", demos, "--out", "/proc/imaginenav-x")
        assert r.exit_code == 2
        (line,) = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert line.startswith("imaginenav: error: /proc/imaginenav-x: cannot create the output here"), line
        assert ".partial-" not in line  # the user's path, not our hidden temporary folder
    with pytest.raises(UserError, match=f"{afile}: is a file, not a folder"):
        with cards.atomic_output_file(afile / "x.json"):
            pass


def test_missing_input_is_one_plain_line(tmp_path):
    line = _fails(tmp_path / "out", tmp_path / "nonexist")
    assert line == f"imaginenav: error: {tmp_path / 'nonexist'}: no such file or folder"
    assert "Errno" not in line


def test_truncated_parquet_is_named(demos, tmp_path):
    t = tmp_path / "t"
    t.mkdir()
    data = (demos / "trajectories.parquet").read_bytes()
    (t / "trajectories.parquet").write_bytes(data[: len(data) // 2])
    for src in (t, t / "trajectories.parquet"):
        line = _fails(tmp_path / "out", src)
        assert f"{t / 'trajectories.parquet'}: truncated or corrupt parquet file" in line, line
    (t / "trajectories.parquet").write_bytes(b"")
    assert "empty parquet file" in _fails(tmp_path / "out", t)


def test_input_format_mismatch_says_what_the_folder_looks_like(demos, tmp_path):
    for fmt in ("habitat_web", "lerobot"):
        line = _fails(tmp_path / "out", demos, "--input-format", fmt)
        assert f"--input-format {fmt}, but this looks like an imaginenav parquet trajectory dataset" in line, line
        assert "pass --input-format parquet" in line


def test_cli_errors_wording_for_os_errors(capsys):
    for exc, want in ((FileNotFoundError(2, "No such file or directory", "/x"), "/x: no such file or folder"),
                      (PermissionError(13, "Permission denied", "/y"), "/y: permission denied"),
                      (FileExistsError("out: output already exists"), "out: output already exists")):
        with pytest.raises(SystemExit) as e:
            with cli_errors():
                raise exc
        assert e.value.code == 2
        assert capsys.readouterr().err == f"imaginenav: error: {want}\n"
    with pytest.raises(OSError):  # an OS error about no file is a bug: keeps its traceback
        with cli_errors():
            raise OSError("something else")
    assert first_line(ValueError("a\nb")) == "a" and first_line(ValueError("")) == "ValueError"


# ----------------------------------------------------------------------------- numeric options


@pytest.mark.parametrize("args, needle", [
    (("--examples", "-1"), "--examples must be >= 0"),
    (("--seed", "-1"), "--seed must be >= 0"),
    (("--hfov", "0"), "--hfov"),
    (("--hfov", "nan"), "--hfov"),
    (("--camera-height", "-0.5"), "--camera-height"),
    (("--min-displacement", "-1"), "--min-displacement must be >= 0"),
    (("--horizon", "0"), "--horizon must be >= 1"),
    (("--min-mean-depth", "nan"), "--min-mean-depth"),
    (("-j", "0"), "-j/--workers must be >= 1"),
])
def test_nonsense_build_options(demos, tmp_path, args, needle):
    _fails(tmp_path / "out", demos, *args, needles=(needle,))


@pytest.mark.parametrize("args, needle", [
    (("--size", "0"), "--size must be >= 8"),
    (("--episodes", "0"), "--episodes must be >= 1"),
    (("--frames", "0"), "--frames must be >= 12"),
    (("-j", "0"), "-j/--workers must be >= 1"),
    (("--lerobot-episodes", "-1"), "--lerobot-episodes must be >= 0"),
])
def test_nonsense_bench_options(tmp_path, args, needle):
    keep = tmp_path / "bench"
    r = h.run_cli("bench", "dataset", *args, "--keep", keep)
    h.assert_clean_failure(r, keep, needle)


def test_examples_zero_writes_no_examples_png(demos, tmp_path):
    out = tmp_path / "out"
    r = h.run_cli("build-dataset", demos, "--out", out, "--examples", "0")
    assert r.exit_code == 0, r.output
    card = json.loads((out / "card.json").read_text())
    assert not (out / "examples.png").exists() and card["files"]["examples"] is None


# ------------------------------------------------------------------------------- empty splits


def test_zero_pairs_is_an_error(tmp_path):
    src = tmp_path / "short"
    with open_trajectory_writer(src) as w:
        w.write(synthetic_episode(0, n_frames=1, height=8, width=8))  # a 1-frame episode: no t + T
    line = _fails(tmp_path / "out", src)
    assert "the input has no pairs" in line and "1 by horizon" in line, line


def test_empty_train_split_is_an_error(tmp_path):
    """--skip-bad-episodes skipping every train episode leaves only val pairs: an error."""
    src = tmp_path / "two_scenes"
    eps = [synthetic_episode(i, n_frames=30, height=8, width=8, seed=1, scene_id=f"s{i % 2}") for i in range(4)]
    with open_trajectory_writer(src) as w:
        for e in eps:
            w.write(e)
    from imaginenav_data.pairs import split_scenes

    train, val = split_scenes(["s0", "s1"], 0.5, 0)

    def table(i, t):  # break the pose of every episode of the train scene
        if eps[i].scene_id not in train:
            return t
        y = t.column("yaw").to_numpy().copy()
        y[2] = np.nan
        return h.replace_column(t, "yaw", y)

    bad = tmp_path / "bad"
    bad.mkdir()
    h.rewrite_parquet(src / "trajectories.parquet", bad / "trajectories.parquet", table_fn=table)
    line = _fails(tmp_path / "out", bad, "--skip-bad-episodes", "--val-fraction", "0.5")
    assert "the train split (1 of 2 scenes) has no pairs" in line, line
    assert "2 bad episodes were skipped" in line
    # when it succeeds, the card's target_stats has mean and std
    out = tmp_path / "ok"
    r = h.run_cli("build-dataset", src, "--out", out, "--val-fraction", "0.5")
    assert r.exit_code == 0, r.output
    st = json.loads((out / "card.json").read_text())["target_stats"]
    assert len(st["mean"]) == len(st["std"]) == 3 and st["count"] > 0


@pytest.mark.parametrize("args,needle", [
    (("--rgb-key", "observation.images.front"), "--rgb-key"),
    (("--pose-layout", "habitat"), "--pose-layout"),
    (("--habitat-frames", "."), "--habitat-frames"),
])
def test_options_of_another_input_format_are_refused(demos, tmp_path, args, needle):
    _fails(tmp_path / "o", str(demos), *args, needles=(needle, "parquet"))
