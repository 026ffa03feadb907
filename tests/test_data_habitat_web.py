"""Habitat-Web reference_replay reader on a small fixture in the real schema, poses checked by hand."""

import gzip
import json
import math

import cv2
import numpy as np
import pytest
import test_data_helpers as h

from imaginenav_data import habitat_web
from imaginenav_data.schema import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, TrajectoryError
from imaginenav_data.trajectories import list_episodes, read_trajectories

S15, C15 = math.sin(math.radians(15)), math.cos(math.radians(15))
YAW0 = math.pi / 2  # identity rotation looks along Habitat -z = floor +y


def _step(action, pos, rot):
    return {"action": action, "agent_state": {"position": pos, "rotation": rot,
                                              "sensor_data": {"rgb": {"position": pos, "rotation": rot}}}}


def _episode_a():
    # start at Habitat (1, 0.1, 2) facing -z; forward, turn left 30, forward (int action), look down/up, STOP
    p0 = [1.0, 0.1, 2.0]
    p1 = [1.0, 0.1, 1.75]  # 0.25 m along -z
    q_left = [0.0, S15, 0.0, C15]  # +30 degrees about +y
    # after the turn the agent faces floor yaw 120 deg: floor step (cos 120, sin 120) * 0.25
    p3 = [1.0 - 0.125, 0.1, 1.75 - 0.25 * math.sin(math.radians(120))]
    return {
        "episode_id": "7",
        "scene_id": "mp3d/abcScene/abcScene.glb",
        "object_category": "chair",
        "start_position": p0,
        "start_rotation": [0, 0, 0, 1],
        "reference_replay": [
            _step("STOP", p0, [0, 0, 0, 1]),  # synthetic start step
            _step("MOVE_FORWARD", p1, [0, 0, 0, 1]),
            _step("TURN_LEFT", p1, q_left),
            _step(1, p3, q_left),  # int action code
            _step("LOOK_DOWN", p3, q_left),
            _step("LOOK_UP", p3, q_left),
            _step("STOP", p3, q_left),  # final STOP: repeats the pose, dropped as a frame
        ],
    }


def _episode_b():
    # no final STOP (truncated replay), turning right on the spot
    q_right = [0.0, -S15, 0.0, C15]
    return {
        "episode_id": "7",  # the same id in another scene: ours are "<scene>:<id>"
        "scene_id": "mp3d/defScene/defScene.glb",
        "object_category": "tv_monitor",
        "info": {"success": False},
        "reference_replay": [
            _step("STOP", [0.0, 0.0, 0.0], [0, 0, 0, 1]),
            _step("TURN_RIGHT", [0.0, 0.0, 0.0], q_right),
            _step("move_forward", [0.25 * math.cos(math.radians(60)), 0.0, -0.25 * math.sin(math.radians(60))],
                  q_right),
        ],
    }


def make_fixture(root, episodes=None, *, depth_as_png=False, frames_per_episode=None):
    """Write ``root/demos/content/*.json.gz`` and ``root/frames/<scene>/<id>/{rgb,depth}``."""
    episodes = episodes or [_episode_a(), _episode_b()]
    demos = root / "demos" / "content"
    demos.mkdir(parents=True)
    by_scene = {}
    for ep in episodes:
        by_scene.setdefault(habitat_web.scene_stem(ep["scene_id"]), []).append(ep)
    for scene, eps in by_scene.items():
        with gzip.open(demos / f"{scene}.json.gz", "wt") as f:
            json.dump({"episodes": eps}, f)
    frames = root / "frames"
    rng = np.random.default_rng(0)
    for ep in episodes:
        d = frames / habitat_web.scene_stem(ep["scene_id"]) / str(ep["episode_id"])
        (d / "rgb").mkdir(parents=True)
        (d / "depth").mkdir(parents=True)
        n = len(ep["reference_replay"]) if frames_per_episode is None else frames_per_episode
        for step in range(n):  # one frame per step, including the final STOP's (ignored)
            cv2.imwrite(str(d / "rgb" / f"{step:05d}.png"), rng.integers(0, 256, (6, 8, 3), dtype=np.uint8))
            depth = np.full((6, 8), 1.0 + 0.5 * step, np.float32)
            if depth_as_png:
                cv2.imwrite(str(d / "depth" / f"{step:05d}.png"), (depth * 1000).astype(np.uint16))
            else:
                np.save(d / "depth" / f"{step:05d}.npy", depth)
    return root / "demos", frames


def test_replay_to_trajectory_by_hand(tmp_path):
    demos, frames = make_fixture(tmp_path)
    eps = {e.episode_id: e for e in read_trajectories(demos, habitat_frames=frames)}
    assert sorted(eps) == ["abcScene:7", "defScene:7"]
    a = eps["abcScene:7"]
    # 7 steps -> 6 frames (steps 0..5); the final STOP is dropped
    assert a.num_frames == 6
    y120 = math.radians(120)
    expected = np.array([
        (1.0, -2.0, YAW0),  # floor (x, -z)
        (1.0, -1.75, YAW0),
        (1.0, -1.75, y120),
        (0.875, -1.75 + 0.25 * math.sin(y120), y120),
        (0.875, -1.75 + 0.25 * math.sin(y120), y120),
        (0.875, -1.75 + 0.25 * math.sin(y120), y120),
    ])
    np.testing.assert_allclose(a.pose, expected, atol=1e-12)
    # action after frame i is reference_replay[i + 1].action; the last frame carries STOP
    assert a.action.tolist() == [MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD, LOOK_DOWN, LOOK_UP, STOP]
    assert a.info["camera_pitch_deg"] == [0, 0, 0, 0, -30, 0]
    assert a.goal == {"type": "objectnav", "category": "chair"} and a.success is True
    assert a.scene_id == "abcScene" and a.info["habitat_episode_id"] == "7"
    # frames joined by step index
    img0 = cv2.imread(str(frames / "abcScene" / "7" / "rgb" / "00000.png"))[..., ::-1]
    assert np.array_equal(a.rgb[0], img0)
    np.testing.assert_allclose(a.depth[:, 0, 0], 1.0 + 0.5 * np.arange(6))

    b = eps["defScene:7"]
    assert b.num_frames == 3 and b.info["truncated"] is True and b.success is False
    assert b.action.tolist() == [TURN_RIGHT, MOVE_FORWARD, STOP]
    np.testing.assert_allclose(b.pose[:, 2], [YAW0, math.radians(60), math.radians(60)], atol=1e-12)
    np.testing.assert_allclose(b.pose[2, :2], [0.125, 0.25 * math.sin(math.radians(60))], atol=1e-12)


def test_depth_png_in_millimetres_and_flat_frames_layout(tmp_path):
    demos, frames = make_fixture(tmp_path, [_episode_a()], depth_as_png=True)
    # move FRAMES/<scene>/<id> to FRAMES/<id>
    (frames / "abcScene" / "7").rename(frames / "7")
    (e,) = list(read_trajectories(demos, habitat_frames=frames))
    np.testing.assert_allclose(e.depth[:, 0, 0], 1.0 + 0.5 * np.arange(6), atol=1e-6)


def test_listing_reads_no_frames(tmp_path):
    demos, _ = make_fixture(tmp_path)
    refs = list_episodes(demos)  # no --habitat-frames needed to list
    assert [(r.episode_id, r.scene_id, r.num_frames) for r in refs] == [("abcScene:7", "abcScene", 6),
                                                                         ("defScene:7", "defScene", 3)]


def test_build_dataset_from_habitat_web(tmp_path):
    demos, frames = make_fixture(tmp_path)
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", demos, "--habitat-frames", frames, "--out", out, "--horizon", "2",
                  "--val-fraction", "0.5", "--min-mean-depth", "0", "--json")
    assert r.exit_code == 0, r.output
    card = json.loads(r.stdout)
    c = card["counts"]
    # episode a: 6 frames, T = 2 -> 4 candidates; dtheta(t): t0 +30 (kept), t1 +30, t2..3 0 -> all kept
    # episode b: 3 frames -> 1 candidate: t0 -> t2 turned right 30 -> kept
    assert c["frames_read"] == 9 and c["dropped_horizon"] == 4 and c["dropped_dtheta"] == 0
    assert c["kept_total"] == 5 and sum(c["kept"].values()) == 5
    assert card["input"]["format"] == "habitat_web"
    assert {tuple(s["scenes"]) for s in card["splits"].values()} == {("abcScene",), ("defScene",)}


def test_unknown_action_and_missing_state(tmp_path):
    ep = _episode_a()
    ep["reference_replay"][2]["action"] = "GRAB_RELEASE"
    with pytest.raises(TrajectoryError, match=r"frame 2: unknown action 'GRAB_RELEASE'"):
        habitat_web.replay_to_trajectory(ep["reference_replay"], "x")
    ep = _episode_a()
    del ep["reference_replay"][1]["agent_state"]["rotation"]
    with pytest.raises(TrajectoryError, match="frame 1: reference_replay step 1 lacks agent_state"):
        habitat_web.replay_to_trajectory(ep["reference_replay"], "x")


def _build(tmp_path, demos, frames, *extra, out_name="pairs"):
    out = tmp_path / out_name
    return out, h.run_cli("build-dataset", demos, "--habitat-frames", frames, "--out", out, *extra)


@pytest.mark.parametrize("rot, needle", [
    ([0, 0, 0, 0], "not a rotation (all-zero quaternion)"),
    ([0, 0, 0, 2.0], "not a unit quaternion"),
    # 10 degrees about the x axis: a tilted agent, not a floor-plane heading
    ([math.sin(math.radians(5)), 0, 0, math.cos(math.radians(5))], "tilts the agent 10.0 degrees off the vertical"),
])
def test_bad_rotations_are_rejected_naming_the_step(tmp_path, rot, needle):
    ep = _episode_a()
    ep["reference_replay"][3]["agent_state"]["rotation"] = rot
    demos, frames = make_fixture(tmp_path, [ep])
    out, r = _build(tmp_path, demos, frames)
    line = h.assert_clean_failure(r, out, "abcScene.json.gz", "episode 'abcScene:7'", "frame 3",
                                  "reference_replay step 3", needle)
    assert line
    # --skip-bad-episodes skips it like any bad episode (then nothing is left: an error too)
    out, r = _build(tmp_path, demos, frames, "--skip-bad-episodes", out_name="skip")
    h.assert_clean_failure(r, out, "every episode was skipped")


def test_small_tilt_and_near_unit_quaternions_are_accepted(tmp_path):
    ep = _episode_a()
    # 0.5 degrees of tilt (float noise of a real replay is far below) and a norm of 1.005
    t = math.radians(0.25)
    ep["reference_replay"][1]["agent_state"]["rotation"] = [math.sin(t), 0, 0, math.cos(t)]
    state = ep["reference_replay"][3]["agent_state"]
    state["rotation"] = [1.005 * v for v in state["rotation"]]
    demos, frames = make_fixture(tmp_path, [ep])
    (e,) = list(read_trajectories(demos, habitat_frames=frames))
    np.testing.assert_allclose(e.pose[3, 2], math.radians(120), atol=1e-9)  # normalised before the heading


def test_episode_without_scene_id_is_an_error(tmp_path):
    ep = _episode_a()
    del ep["scene_id"]
    demos, frames = make_fixture(tmp_path, [dict(ep, scene_id="mp3d/abcScene/abcScene.glb")])
    # rewrite the episode file without the scene id
    (f,) = list(demos.rglob("*.json.gz"))
    with gzip.open(f, "wt") as fh:
        json.dump({"episodes": [ep]}, fh)
    habitat_web._CACHE.clear()
    out, r = _build(tmp_path, demos, frames)
    h.assert_clean_failure(r, out, str(f), "episode #0 (episode_id '7')", "no scene_id")


def test_camera_pitch_is_used_and_recorded(tmp_path):
    demos, frames = make_fixture(tmp_path, [_episode_a()])
    # T = 1: frame 4 (after LOOK_DOWN, pitch -30) has a target (frame 5, same pose)
    out, r = _build(tmp_path, demos, frames, "--horizon", "1", "--min-mean-depth", "0", "--val-fraction", "0",
                    "--examples", "8", "--hfov", "90", "--json")
    assert r.exit_code == 0, r.output
    card = json.loads(r.stdout)
    cam = card["camera"]
    assert cam["pitched_pairs"] == 1 and "camera_pitch_deg" in cam["pitch_source"]
    assert cam["hfov_deg"] == 90.0 and cam["source"]["hfov_deg"] == "option --hfov"
    assert cam["height_m"] == 0.88 and cam["source"]["height_m"].startswith("default")
    assert (out / "examples.png").is_file()


# ------------------------------------------------------------------ issue 6: frames of the right scene


def _two_scenes_same_id(tmp_path):
    """Episode id '0' in two scenes (Habitat-Web ids repeat across files)."""
    a = dict(_episode_a(), episode_id="0", scene_id="mp3d/xyzScene1/xyzScene1.glb")
    b = dict(_episode_a(), episode_id="0", scene_id="mp3d/abcScene2/abcScene2.glb")
    return make_fixture(tmp_path, [a, b])


def test_flat_frames_of_a_repeated_episode_id_are_an_error_not_another_scenes_frames(tmp_path):
    import shutil

    demos, frames = _two_scenes_same_id(tmp_path)
    # the flat FRAMES/<episode_id>/ layout holds one scene's frames only: abcScene2:0 must not take them
    (frames / "xyzScene1" / "0").rename(frames / "0")
    shutil.rmtree(frames / "abcScene2")
    shutil.rmtree(frames / "xyzScene1")
    out, r = _build(tmp_path, demos, frames)
    h.assert_clean_failure(r, out, "ambiguous frames folder", "'abcScene2:0'", "'xyzScene1:0'",
                           "FRAMES/<scene>/<episode_id>/")


def test_frames_folder_of_one_scene_does_not_match_another_scenes_episodes(tmp_path):
    demos, frames = _two_scenes_same_id(tmp_path)
    out, r = _build(tmp_path, demos, frames / "xyzScene1")
    h.assert_clean_failure(r, out, "episode 'abcScene2:0'", "frames folder of scene 'xyzScene1'")
    # pointed at the right folder, each episode gets its own scene's frames
    eps = {e.episode_id: e for e in read_trajectories(demos, habitat_frames=frames)}
    for scene in ("xyzScene1", "abcScene2"):
        img0 = cv2.imread(str(frames / scene / "0" / "rgb" / "00000.png"))[..., ::-1]
        assert np.array_equal(eps[f"{scene}:0"].rgb[0], img0)
    assert not np.array_equal(eps["xyzScene1:0"].rgb, eps["abcScene2:0"].rgb)


def test_pirlnav_replay_without_poses_says_what_to_do(tmp_path):
    ep = _episode_a()
    for step in ep["reference_replay"]:
        step["agent_state"] = None  # PIRLNav / HM3D human demonstrations
    demos, frames = make_fixture(tmp_path, [ep])
    out, r = _build(tmp_path, demos, frames)
    h.assert_clean_failure(r, out, "abcScene.json.gz", "reference_replay step 0 has agent_state null",
                           "PIRLNav", "replay its actions in Habitat-Sim", "docs/data.md")


def test_missing_frames_option_names_the_input_file(tmp_path):
    demos, _ = make_fixture(tmp_path, [_episode_a()])
    out = tmp_path / "pairs"
    r = h.run_cli("build-dataset", demos, "--out", out)
    h.assert_clean_failure(r, out, str(demos / "content" / "abcScene.json.gz"), "needs the rendered frames",
                           "--habitat-frames")


def test_inspect_habitat_web_writes_nothing(tmp_path):
    demos, frames = make_fixture(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    r = h.run_cli("inspect", demos, "--habitat-frames", frames, "--horizon", "2", "--val-fraction", "0.5",
                  "--min-mean-depth", "0")
    assert r.exit_code == 0, r.output
    for needle in ("(habitat_web): 2 episodes, 9 frames, 2 scenes", "Habitat agent_state",
                   "pairs: 5 of 9 frames; dropped 4 by horizon", "nothing written"):
        assert needle in r.stdout, (needle, r.stdout)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
