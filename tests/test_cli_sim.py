"""The simulator's CLI as a user runs it: outputs, and one-line errors on bad input."""

import gzip
import json
import subprocess
import sys

import pytest
from clitools import one_line_error, run_cli

from imaginenav_eval.evaluation.splits import load_split
from imaginenav_eval.sim.episodes import load_episodes


def test_help_is_fast_and_lists_commands():
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import imaginenav_eval.cli.app"],
                         capture_output=True, text=True)
    loaded = {line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if "|" in line}
    heavy = [m for m in ("torch", "lerobot", "moderngl", "cv2", "pandas", "pyarrow", "scipy", "numpy") if m in loaded]
    assert heavy == [], f"imported at start-up: {heavy}"
    res = run_cli("--help")
    for cmd in ("sim", "bench", "collect-demos", "build-dataset"):
        assert cmd in res.output


def test_sim_show_writes_pictures_and_glb(tmp_path):
    out = tmp_path / "house"
    res = run_cli("sim", "show", "--seed", "2", "--out", str(out), "--size", "64")
    assert res.exit_code == 0, res.output
    names = {p.name for p in out.iterdir()}
    assert {"map.png", "panorama.png", "rgb_level.png", "depth_level.png", "semantic_level.png", "card.json",
            "house.json", "house_000002.glb"} <= names
    card = json.loads((out / "card.json").read_text())
    assert card["scene_id"] == "grid/house_000002.glb" and card["triangles"] > 100
    # refuses to overwrite without --overwrite, leaving the old output intact
    res = run_cli("sim", "show", "--seed", "2", "--out", str(out))
    one_line_error(res, str(out), "--overwrite", code=None)
    assert (out / "map.png").exists()


def test_sim_episodes_split_and_seed_range(tmp_path):
    f = tmp_path / "eps.json.gz"
    res = run_cli("sim", "episodes", "--seeds", "3..4", "--task", "objectnav", "--task", "pointnav", "--per-scene", "2",
               "--out", str(f))
    assert res.exit_code == 0, res.output
    eps = load_episodes(f)
    assert len(eps) == 8 and {e.task for e in eps} == {"objectnav", "pointnav"}
    body = json.loads(gzip.decompress(f.read_bytes()))
    ep = body["episodes"][0]
    for key in ("episode_id", "scene_id", "start_position", "start_rotation", "object_category", "goals", "info"):
        assert key in ep
    assert ep["goals"][0]["view_points"][0]["agent_state"]["position"][1] == 0.0  # y up, on the floor
    assert body["generator_version"]


def test_grid_val_matches_its_recorded_checksum(tmp_path):
    sp = load_split("grid-val")
    assert len(sp.seeds) == 20 and sp.episodes_per_scene["objectnav"] == 10
    res = run_cli("sim", "episodes", "--split", "grid-val", "--out", str(tmp_path / "val.json"))
    assert res.exit_code == 0, res.output
    assert sp.checksums["episodes"][:12] in res.output
    assert len(load_episodes(tmp_path / "val.json")) == sum(json.loads(sp.path.read_text())["episode_counts"].values())


@pytest.mark.parametrize("args,needles", [
    (("--split", "grid-nope"), ("grid-nope", "available")),
    (("--seeds", "9..3"), ("--seeds",)),
    (("--seeds", "a-b"), ("--seeds",)),
    (("--seeds", "1", "--task", "flying"), ("--task",)),
    (("--seeds", "1", "--per-scene", "0"), ("--per-scene",)),
])
def test_sim_episodes_bad_options(tmp_path, args, needles):
    out = tmp_path / "x.json"
    res = run_cli("sim", "episodes", *args, "--out", str(out))
    one_line_error(res, *needles, code=None)
    assert not out.exists()


def test_episode_file_errors_name_file_episode_and_field(tmp_path):
    from imaginenav_data.errors import UserError

    good = tmp_path / "good.json"
    assert run_cli("sim", "episodes", "--seeds", "1", "--per-scene", "1", "--out", str(good)).exit_code == 0
    body = json.loads(good.read_text())

    def bad(mutate, needle):
        b = json.loads(json.dumps(body))
        mutate(b["episodes"][0])
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(b))
        with pytest.raises(UserError) as ei:
            load_episodes(p)
        msg = str(ei.value)
        assert str(p) in msg and "episode 0" in msg and needle in msg, msg

    bad(lambda e: e.pop("start_position"), "start_position")
    bad(lambda e: e.__setitem__("start_position", [1, "x", 0]), "start_position")
    bad(lambda e: e.__setitem__("start_rotation", [0, 0, 0, 3]), "start_rotation")
    bad(lambda e: e.__setitem__("scene_id", "mp3d/x.glb"), "scene_id")
    bad(lambda e: e.__setitem__("object_category", "unicorn"), "object_category")
    bad(lambda e: e.__setitem__("goals", []), "goals")
    bad(lambda e: e["info"].pop("geodesic_distance"), "geodesic_distance")
    (tmp_path / "trunc.json.gz").write_bytes(gzip.compress(good.read_bytes())[:40])
    with pytest.raises(UserError, match="trunc.json.gz"):
        load_episodes(tmp_path / "trunc.json.gz")
    b = dict(body, generator_version="grid-house-0")
    (tmp_path / "old.json").write_text(json.dumps(b))
    with pytest.raises(UserError, match="generator_version"):
        load_episodes(tmp_path / "old.json")


def test_bench_sim_json_reports_measurements():
    res = run_cli("bench", "sim", "--json", "--frames", "100", "--panoramas", "20", "--steps", "100", "--houses", "2",
               "--size", "32")
    assert res.exit_code == 0, res.output
    d = json.loads(res.output.strip().splitlines()[-1])
    for k in ("frames_per_s", "panoramas_per_s", "steps_per_s", "resolution", "threads"):
        assert k in d
    assert d["frames_per_s"] > 0 and d["resolution"] == "32x32" and d["threads"] == 1
    assert d["house_setup_s_mean"] == pytest.approx(d["house_s_mean"] + d["house_render_s_mean"])
    assert 0 < d["house_render_s_mean"] <= d["house_render_s_max"]


def test_bench_demos_reports_one_house_and_many():
    res = run_cli("bench", "demos", "--json", "-n", "3", "--episodes-per-house", "1", "--size", "32",
                  "--demonstrator", "shortest-path", "--noise", "0.1")
    assert res.exit_code == 0, res.output
    d = json.loads(res.output.strip().splitlines()[-1])
    assert d["houses"] == 3 and d["episodes"] == 3 and d["episodes_per_house"] == 1 and d["noise"] == 0.1
    assert d["one_house_seed"] in load_split("grid-train").seeds[:3]
    assert d["slowdown"] == pytest.approx(d["one_house_frames_per_s"] / d["frames_per_s"])
    assert d["frames"] > 0 and d["one_house_frames"] > 0
    one_line_error(run_cli("bench", "demos", "-j", "2", "--core", "0"), "--core", code=None)


@pytest.mark.parametrize("args,needle", [
    (("--demonstrator", "robot"), "--demonstrator"),
    (("--task", "pointnav"), "pointnav"),
    (("--format", "hdf5"), "--format"),
    (("--split", "nope"), "nope"),
    (("--seeds", ""), "--seeds"),
    (("--demonstrator", "shortest-path", "--noise", "1.5"), "--noise"),
    (("--demonstrator", "shortest-path", "--noise", "-0.1"), "--noise"),
    (("--size", "0"), "--size"),
    (("--max-steps", "0"), "--max-steps"),
    (("--episodes", "0"), "--episodes"),
    (("-j", "0"), "-j"),
])
def test_collect_demos_bad_options(tmp_path, args, needle):
    out = tmp_path / "demos"
    one_line_error(run_cli("collect-demos", "--out", str(out), *args), needle, code=None)
    assert not out.exists()


@pytest.fixture(scope="module")
def episode_body(tmp_path_factory):
    f = tmp_path_factory.mktemp("eps") / "good.json"
    res = run_cli("sim", "episodes", "--seeds", "1000", "--per-scene", "1", "--task", "insinav", "--out", str(f))
    assert res.exit_code == 0
    return json.loads(f.read_text())


@pytest.mark.parametrize("mutate,needle", [
    (lambda e: e.__setitem__("start_position", [0.0, 0.0, 0.0]), "not navigable"),
    (lambda e: e.__setitem__("start_position", [500.0, 0.0, 0.0]), "outside"),
    (lambda e: e["goal_image"].__setitem__("position", [1.0, 2.0]), "goal_image.position"),
    (lambda e: e["goal_image"].__setitem__("rotation", [0, "a", 0, 1]), "goal_image.rotation"),
    (lambda e: e.__setitem__("goal_object_id", 0), "goal_object_id"),
    (lambda e: e["info"].__setitem__("geodesic_distance", float("nan")), "geodesic_distance"),
    (lambda e: e["info"].__setitem__("geodesic_distance", True), "geodesic_distance"),
    (lambda e: e.__setitem__("start_rotation", [0.7071, 0.0, 0.0, 0.7071]), "tilts"),
    (lambda e: [g.__setitem__("object_id", 999) for g in e["goals"]] and e.__setitem__("goal_object_id", 999), "999"),
])
def test_collect_demos_bad_episode_files(tmp_path, episode_body, mutate, needle):
    body = json.loads(json.dumps(episode_body))
    mutate(body["episodes"][0])
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(body).replace("NaN", "NaN"))
    out = tmp_path / "demos"
    res = run_cli("collect-demos", "--episodes-file", str(f), "--out", str(out))
    one_line_error(res, str(f), needle, code=None)
    assert not out.exists()


def test_collect_demos_output_is_a_file(tmp_path):
    f = tmp_path / "x.json"
    f.write_text("{}")
    one_line_error(run_cli("collect-demos", "--out", str(f), "--overwrite"), "is a file", code=None)
    assert f.read_text() == "{}"


def test_episode_file_count_checks(tmp_path, episode_body):
    f = tmp_path / "e.json"
    f.write_text(json.dumps(episode_body))
    n = len(episode_body["episodes"])
    one_line_error(run_cli("collect-demos", "--episodes-file", str(f), "-n", str(n + 5), "--out", str(tmp_path / "o")),
                    "holds only")
    one_line_error(run_cli("sim", "episodes", "--seeds", "1", "--out", str(f)), "--overwrite", code=None)


@pytest.mark.parametrize("args,needle", [
    (("--size", "0"), "--size"),
    (("--frames", "0"), "--frames"),
    (("--houses", "0"), "--houses"),
])
def test_bench_sim_bad_options(args, needle):
    one_line_error(run_cli("bench", "sim", *args), needle, code=None)


@pytest.mark.parametrize("args,needle", [
    (["sim", "show", "--seed", "abc"], "--seed"),
    (["nosuchcommand"], "nosuchcommand"),
    (["collect-demos", "--bogus", "x"], "--bogus"),
    (["build-dataset"], "INPUT"),
])
def test_usage_errors_are_one_line_through_the_entry_point(args, needle):
    res = subprocess.run([sys.executable, "-c", "from imaginenav_eval.cli.app import main; main()", *args],
                         capture_output=True, text=True)
    assert res.returncode == 2
    lines = [l for l in res.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("imaginenav: error:") and needle in lines[0], res.stderr


def test_sim_episodes_goal_images_failure_leaves_no_episode_file(tmp_path):
    gi = tmp_path / "gi"
    gi.mkdir()
    out = tmp_path / "e.json"
    one_line_error(run_cli("sim", "episodes", "--seeds", "0", "--task", "insinav", "--per-scene", "1",
                         "--goal-images", str(gi), "--out", str(out)), str(gi))
    assert not out.exists()
    res = run_cli("sim", "episodes", "--seeds", "0", "--task", "insinav", "--per-scene", "2",
               "--goal-images", str(tmp_path / "gi2"), "--out", str(out))
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "gi2").glob("*.png"))) == 2


def test_negative_seeds_and_overwriting_files_are_refused(tmp_path):
    one_line_error(run_cli("sim", "episodes", "--seeds", "1", "--episode-seed", "-1",
                           "--out", str(tmp_path / "e.json")), "--episode-seed")
    one_line_error(run_cli("collect-demos", "--seed", "-1", "--out", str(tmp_path / "d")), "--seed", code=None)
    f = tmp_path / "file.json"
    f.write_text("keep")
    one_line_error(run_cli("sim", "show", "--seed", "1", "--out", str(f), "--overwrite"), "is a file", code=None)
    assert f.read_text() == "keep" and not [p for p in tmp_path.iterdir() if p.name.startswith(".file")]
