"""The large house preset (issue #20, scale): HM3D-sized houses, their scene ids and grid-val-large."""

import json

import numpy as np
import pytest
from clitools import one_line_error, run_cli

from imaginenav_data.errors import UserError
from imaginenav_data.schema import MOVE_FORWARD, TURN_LEFT
from imaginenav_eval.evaluation.splits import load_split
from imaginenav_eval.sim import GENERATOR_VERSION, generator_version
from imaginenav_eval.sim import house_generator as G
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_split_episodes, load_episodes, save_episodes
from imaginenav_eval.sim.house import parse_scene_id, scene_id_for_seed, seed_from_scene_id
from imaginenav_eval.sim.house_generator import MIN_ROOM, PRESETS, generate_house, house_for_scene

SEEDS = range(200, 205)  # the first houses of grid-val-large


@pytest.fixture(scope="module")
def large():
    return {s: generate_house(s, "large") for s in SEEDS}


def _mesh_bytes(h):
    m = h.mesh
    return b"".join(a.tobytes() for a in (m.positions, m.normals, m.uvs, m.material, m.instance))


def test_same_seed_same_large_house_and_mesh(large):
    again = generate_house(200, "large")
    assert again.summary() == large[200].summary()
    assert _mesh_bytes(again) == _mesh_bytes(large[200])
    assert again.preset == "large" and again.generator_version == "grid-house-large-1" == generator_version("large")


def test_large_differs_from_standard_and_standard_is_unchanged(large):
    std = generate_house(200)
    assert std.summary() != large[200].summary()
    assert std == generate_house(200, "standard")
    assert (std.preset, std.generator_version, std.scene_id) == ("standard", GENERATOR_VERSION, "grid/house_000200.glb")


def test_large_houses_meet_their_ranges(large):
    p = PRESETS["large"]
    areas, std_areas = [], []
    for s, h in large.items():
        assert p.rooms[0] <= len(h.rooms) <= p.rooms[1], s
        assert any(r.type == "hallway" for r in h.rooms), s  # always a corridor
        for r in h.rooms:
            x0, y0, x1, y1 = r.rect
            if r.type != "hallway":
                assert MIN_ROOM - 1e-6 <= min(x1 - x0, y1 - y0) and max(x1 - x0, y1 - y0) <= p.max_room + 1e-6
        areas.append(sum(r.area for r in h.rooms))
        std_areas.append(sum(r.area for r in generate_house(s).rooms))
        # more furniture: several objects per room, every category a known semantic class
        assert len(h.objects) >= 3 * len(h.rooms), s
        assert {o.category for o in h.objects} <= set(G.O.CATEGORIES[1:])
    assert all(120.0 <= a <= 350.0 for a in areas), areas
    assert np.mean(areas) >= 1.8 * np.mean(std_areas)


def test_large_houses_are_connected_and_checked_placement_matches_the_grid(monkeypatch):
    reaches = []
    init = G._Reach.__init__

    def keep(self, house):
        init(self, house)
        reaches.append(self)

    monkeypatch.setattr(G._Reach, "__init__", keep)
    dropped = []
    ensure = G._ensure_connected

    def count(house):
        n = len(house.objects)
        ensure(house)
        dropped.append(n - len(house.objects))

    monkeypatch.setattr(G, "_ensure_connected", count)
    for s in (201, 203):
        h = generate_house(s, "large")
        g = h.navgrid
        assert g.doors_connected(h)  # every door and every room in one region
        # the incrementally kept map is exactly the grid built from scratch: nothing had to be dropped
        assert (reaches[-1].navigable == g.navigable).all() and (reaches[-1].obstacles == g.obstacles).all()
        assert dropped[-1] == 0
        assert ([o.id for o in h.objects] == list(range(1, len(h.objects) + 1)))


def test_scene_id_round_trips_with_the_preset():
    assert scene_id_for_seed(7, "large") == "grid-large/house_000007.glb"
    assert parse_scene_id("grid-large/house_000007.glb") == ("large", 7)
    assert parse_scene_id("grid/house_000007.glb") == ("standard", 7)
    assert parse_scene_id("house_000007") == ("standard", 7)  # as before presets
    assert seed_from_scene_id("grid-large/house_000007.glb") == 7
    h = house_for_scene("grid-large/house_000007.glb")
    assert h.scene_id == "grid-large/house_000007.glb" and h.preset == "large" and h.seed == 7
    assert h.summary() == generate_house(7, "large").summary()
    with pytest.raises(ValueError, match="grid-large"):
        parse_scene_id("mp3d/abc.glb")


def test_unknown_preset_is_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown house preset 'huge'; choose standard or large"):
        generate_house(1, "huge")
    with pytest.raises(ValueError, match="unknown house preset"):
        scene_id_for_seed(1, "huge")
    one_line_error(run_cli("sim", "show", "--house-preset", "huge", "--out", tmp_path / "s"),
                   "--house-preset", "unknown house preset 'huge'", "standard or large")
    one_line_error(run_cli("bench", "sim", "--house-preset", "tiny"), "--house-preset", "tiny")
    bad = json.loads(load_split("grid-val-large").path.read_text())
    bad["preset"] = "huge"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(UserError, match="field 'preset' 'huge'"):
        load_split(str(tmp_path / "bad.json"))
    one_line_error(run_cli("sim", "episodes", "--split", tmp_path / "bad.json", "--out", tmp_path / "e.json"),
                   "field 'preset'")


def test_an_episode_of_grid_val_large_resets_a_navenv_and_steps():
    sp = load_split("grid-val-large")
    assert sp.preset == "large" and len(sp.seeds) == 20
    assert sp.episodes_per_scene == {"objectnav": 10, "insinav": 5}
    eps, houses, counts = generate_split_episodes(sp.seeds[:1], sp.episodes_per_scene, sp.episode_seed,
                                                  progress=False, preset=sp.preset)
    assert counts["objectnav"] == 10 and houses[sp.seeds[0]].preset == "large"
    ep = eps[0]
    assert ep.scene_id == "grid-large/house_000200.glb" and ep.preset == "large"
    assert ep.episode_id == "large-200-objectnav-0"
    env = NavEnv(render=False)
    env.load_house(200)  # the standard house of the same seed first: the cache keeps them apart
    std = env.house
    obs = env.reset(ep)
    assert env.house.preset == "large" and env.house is not std
    assert env.distance_to_goal() == pytest.approx(ep.geodesic_distance, abs=0.15)
    for a in (TURN_LEFT, MOVE_FORWARD, MOVE_FORWARD):
        obs, _, done, info = env.step(a)
    assert env.steps == 3 and not done and obs["pose"] is not None
    env.close()


def test_episode_files_of_large_houses_record_their_version(tmp_path):
    sp = load_split("grid-val-large")
    eps, houses, _ = generate_split_episodes(sp.seeds[:1], {"objectnav": 2}, sp.episode_seed, progress=False,
                                             preset="large")
    f = save_episodes(tmp_path / "e.json", eps, houses)
    body = json.loads(f.read_text())
    assert body["generator_version"] == "grid-house-large-1"
    assert [e.scene_id for e in load_episodes(f)] == [e.scene_id for e in eps]
    body["generator_version"] = GENERATOR_VERSION  # a large house under the standard version: refused
    (tmp_path / "bad.json").write_text(json.dumps(body))
    with pytest.raises(UserError, match="is a large house but the file's 'generator_version'"):
        load_episodes(tmp_path / "bad.json")


def test_grid_val_large_matches_its_recorded_checksum_and_a_tampered_one_fails(tmp_path):
    sp = load_split("grid-val-large")
    res = run_cli("sim", "episodes", "--split", "grid-val-large", "--out", tmp_path / "val.json", "--no-progress")
    assert res.exit_code == 0, res.output
    assert sp.checksums["episodes"][:12] in res.output
    counts = json.loads(sp.path.read_text())["episode_counts"]
    eps = load_episodes(tmp_path / "val.json")
    assert len(eps) == sum(counts.values()) and counts["objectnav"] == 200
    assert {e.preset for e in eps} == {"large"}
    # a tampered checksum (on a two-house copy of the split, to stay fast) fails with the existing error
    d = json.loads(sp.path.read_text())
    d["scene_seeds"] = {"start": 200, "stop": 202}
    d["checksums"] = {"episodes": "0" * 64}
    (tmp_path / "tampered.json").write_text(json.dumps(d))
    one_line_error(run_cli("sim", "episodes", "--split", tmp_path / "tampered.json", "--out", tmp_path / "t.json"),
                   "the generator now gives different episodes than the split recorded", "000000000000")
    assert not (tmp_path / "t.json").exists()


def test_frame_commands_refuse_a_large_split_in_one_line(tmp_path):
    one_line_error(run_cli("collect-frames", "--split", "grid-val-large", "--out", tmp_path / "f"),
                   "takes standard houses only", "grid-val-large")
    one_line_error(run_cli("sim", "episodes", "--split", "grid-val-large", "--house-preset", "standard",
                           "--out", tmp_path / "e.json"), "holds large houses")
