import dataclasses

import numpy as np
import pytest

from imaginenav_eval.sim.house import scene_id_for_seed, seed_from_scene_id
from imaginenav_eval.sim.house_generator import MAX_ROOM, MIN_ROOM, generate_house
from imaginenav_eval.sim.objects import GOAL_CATEGORIES

SEEDS = range(40)


@pytest.fixture(scope="module")
def houses():
    return [generate_house(s) for s in SEEDS]


def test_same_seed_same_house_and_mesh():
    a, b = generate_house(7), generate_house(7)
    assert a.summary() == b.summary()
    for f in ("positions", "normals", "uvs", "material", "instance"):
        assert np.array_equal(getattr(a.mesh, f), getattr(b.mesh, f))
    assert generate_house(8).summary() != a.summary()


def test_room_counts_sizes_and_types(houses):
    for h in houses:
        assert 4 <= len(h.rooms) <= 10, h.scene_id
        for r in h.rooms:
            x0, y0, x1, y1 = r.rect
            w, d = x1 - x0, y1 - y0
            if r.type == "hallway":
                assert 1.2 - 1e-6 <= min(w, d) <= 1.6 + 1e-6
            else:
                assert MIN_ROOM - 1e-6 <= min(w, d) and max(w, d) <= MAX_ROOM + 1e-6, (h.scene_id, r)
        types = {r.type for r in h.rooms}
        assert "living_room" in types and "bathroom" in types and "bedroom" in types


def test_doors_widths_and_every_room_reachable(houses):
    for h in houses:
        for d in h.doors:
            width = d.span[1] - d.span[0]
            if d.kind == "door":
                assert 0.8 - 1e-6 <= width <= 1.0 + 1e-6
            else:
                assert 1.2 - 1e-6 <= width <= 2.0 + 1e-6
        # one connected region reaches every room
        g = h.navgrid
        main = g.main_region()
        for r in h.rooms:
            x0, y0, x1, y1 = r.rect
            r0, c0 = g.to_cell(x0, y0)
            r1, c1 = g.to_cell(x1, y1)
            assert main[r0:r1, c0:c1].any(), (h.scene_id, r.type)
    assert any(d.kind == "archway" for h in houses for d in h.doors)


def test_objects_follow_room_priors(houses):
    where = {}
    for h in houses:
        for o in h.objects:
            where.setdefault(o.category, set()).add(h.rooms[o.room].type)
    assert where["bed"] <= {"bedroom"}
    assert where["toilet"] <= {"bathroom"}
    assert where["sofa"] <= {"living_room"}
    assert where["chair"] <= {"kitchen", "dining_room", "office", "living_room", "bedroom"}
    seen = set(where)
    for c in GOAL_CATEGORIES + ("table", "counter", "wardrobe", "sink"):
        assert c in seen, c
    # objects lie inside their room and do not overlap each other (stacked tv excepted)
    for h in houses:
        for o in h.objects:
            x0, y0, x1, y1 = h.rooms[o.room].rect
            b = o.bbox
            assert x0 <= b[0] and b[2] <= x1 and y0 <= b[1] and b[3] <= y1
        floor = [o for o in h.objects if o.support is None]
        for i, a in enumerate(floor):
            for b in floor[i + 1:]:
                ov = (min(a.bbox[2], b.bbox[2]) - max(a.bbox[0], b.bbox[0]),
                      min(a.bbox[3], b.bbox[3]) - max(a.bbox[1], b.bbox[1]))
                assert not (ov[0] > 1e-6 and ov[1] > 1e-6), (h.scene_id, a.category, b.category)


def test_several_instances_have_their_own_variants(houses):
    multi = 0
    for h in houses:
        for c in ("chair", "bed", "sofa"):
            objs = h.objects_of(c)
            if len({o.variant for o in objs}) >= 2:
                multi += 1
    assert multi > 5


def test_mesh_is_consistent(houses):
    m = houses[0].mesh
    assert m.positions.shape[0] % 3 == 0
    assert len(m.instances) == len(houses[0].objects) + 1
    assert set(np.unique(m.instance)) == {0} | {o.id for o in houses[0].objects}
    # every normal is a unit axis vector and triangles wind counter-clockwise around it
    tri = m.positions.reshape(-1, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.allclose(n, m.normals[::3], atol=1e-5)
    lut = m.instance_to_category()
    assert lut[0] == 0 and all(lut[o.id] == o.category_index for o in houses[0].objects)


def test_glb_export_round_trips(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    h = generate_house(3)
    p = h.mesh.export_glb(tmp_path / "h.glb")
    scene = trimesh.load(p)
    total = sum(len(g.faces) for g in scene.geometry.values())
    assert total == h.mesh.num_triangles
    # y-up in glTF: the ceiling height 2.6 m is the max y
    bounds = scene.bounds
    assert abs(bounds[1][1] - 2.61) < 0.02


def test_scene_id_round_trip():
    assert seed_from_scene_id(scene_id_for_seed(42)) == 42
    with pytest.raises(ValueError):
        seed_from_scene_id("mp3d/abc.glb")
    with pytest.raises(ValueError):
        generate_house(-1)


def test_house_objects_dataclass_ids_dense(houses):
    for h in houses:
        ids = [o.id for o in h.objects]
        assert ids == list(range(1, len(ids) + 1))
        for o in h.objects:
            if o.support is not None:
                assert h.object(o.support).category in ("cabinet", "desk")
            assert dataclasses.asdict(o)


def test_seeds_at_floating_point_boundaries_generate():
    # 586 and 2660 once crashed: a hallway left 2.4999999999999996 m where 2.5 m was needed
    for s in (586, 2660):
        h = generate_house(s)
        assert 4 <= len(h.rooms) <= 10
        for r in h.rooms:
            x0, y0, x1, y1 = r.rect
            if r.type != "hallway":
                assert min(x1 - x0, y1 - y0) >= MIN_ROOM - 1e-6


def _sim_imports() -> dict[str, set[str]]:
    """``imaginenav_eval.sim`` module -> the sim modules it imports, function-level imports included."""
    import ast
    from pathlib import Path

    import imaginenav_eval.sim as sim

    folder = Path(sim.__file__).parent
    names = {p.stem for p in folder.glob("*.py") if p.stem != "__init__"}
    out = {}
    for name in names:
        deps = set()
        for node in ast.walk(ast.parse((folder / f"{name}.py").read_text())):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level == 1:  # from .mesh import ... / from . import mesh
                    mod = f"imaginenav_eval.sim.{mod}" if mod else "imaginenav_eval.sim"
                cands = [mod] + [f"{mod}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                cands = [a.name for a in node.names]
            else:
                continue
            for c in cands:
                if c.startswith("imaginenav_eval.sim.") and c.split(".")[2] in names:
                    deps.add(c.split(".")[2])
        out[name] = deps - {name}
    return out


def test_sim_modules_import_no_circle_and_house_data_stands_alone():
    g = _sim_imports()
    assert "navgrid" not in g["house"] and "house_generator" not in g["house"], g["house"]

    def reaches(a, b):
        todo, seen = [a], set()
        while todo:
            for d in g[todo.pop()]:
                if d == b:
                    return True
                if d not in seen:
                    seen.add(d)
                    todo.append(d)
        return False

    circles = sorted(m for m in g if reaches(m, m))
    assert not circles, f"modules on an import circle: {circles}"


def test_generated_house_carries_the_grid_of_its_final_layout():
    from imaginenav_eval.sim.house import House
    from imaginenav_eval.sim.navgrid import NavGrid

    for seed in (0, 5):
        h = generate_house(seed)
        fresh = NavGrid.from_house(h)
        for f in ("walls", "obstacles", "navigable", "component"):
            assert np.array_equal(getattr(h.navgrid, f), getattr(fresh, f)), (seed, f)
        assert h.navgrid.main_component == fresh.main_component
    # a house built by hand has no grid until one is attached; the message says how
    bare = House(h.seed, h.rooms, h.doors, h.walls, h.objects, h.bounds)
    assert bare == h  # the grid is not part of the data
    with pytest.raises(AttributeError, match="no navigation grid attached"):
        _ = bare.navgrid
    bare.navgrid = fresh
    assert bare.navgrid is fresh


def test_mesh_builder_boxes_and_quads_keep_call_order_and_face_layout():
    """add_box makes its faces in one vectorised pass; the triangles still come in call order
    (a quad between two boxes stays between them) with each face's corners, winding and UVs."""
    from imaginenav_eval.sim.mesh import MeshBuilder

    mb = MeshBuilder()
    mb.add_box((0.0, 0.0, 0.0), (1.0, 2.0, 3.0), 1, instance=4, faces=("+z",), tile=0.5)
    quad = [(0, 0, 5), (1, 0, 5), (1, 1, 5), (0, 1, 5)]
    mb.add_quad(quad, (0, 0, 1), [(0, 0), (1, 0), (1, 1), (0, 1)], 2)
    mb.add_box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 3, faces=("-x", "+y"))
    mb.add_box((0.0, 0.0, 0.0), (0.0, 1.0, 1.0), 3)  # empty: nothing
    m = mb.build(np.zeros((4, 2, 2, 3), np.uint8), ["a", "b", "c", "d"], [{"id": 0}])
    assert m.positions.shape == (24, 3) and m.material.tolist() == [1] * 6 + [2] * 6 + [3] * 12
    assert m.instance.tolist() == [4] * 6 + [0] * 18
    np.testing.assert_array_equal(m.positions[:6], [[0, 0, 3], [1, 0, 3], [1, 2, 3], [0, 0, 3], [1, 2, 3], [0, 2, 3]])
    np.testing.assert_array_equal(m.uvs[:6], m.positions[:6, :2] / 0.5)
    np.testing.assert_array_equal(m.positions[6:12], np.asarray(quad, np.float32)[[0, 1, 2, 0, 2, 3]])
    tri = m.positions.reshape(-1, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    np.testing.assert_allclose(n / np.linalg.norm(n, axis=1, keepdims=True), m.normals[::3])
    assert m.normals[12].tolist() == [-1, 0, 0] and m.normals[18].tolist() == [0, 1, 0]
    np.testing.assert_array_equal(m.uvs[12:18], m.positions[12:18][:, [1, 2]])  # -x face: (y, z)
    np.testing.assert_array_equal(m.uvs[18:], m.positions[18:][:, [0, 2]])  # +y face: (x, z)


@pytest.mark.parametrize("rot, lo, hi", [(0, (9.0, 21.0), (10.0, 23.0)), (1, (7.0, 19.0), (9.0, 20.0)),
                                         (2, (10.0, 17.0), (11.0, 19.0)), (3, (11.0, 20.0), (13.0, 21.0))])
def test_rotate_parts_and_footprint(rot, lo, hi):
    from imaginenav_eval.sim.objects import footprint, rotate_parts

    parts = rotate_parts([((-1.0, 1.0, 0.0), (0.0, 3.0, 0.5), "wood")], rot, (10.0, 20.0, 0.25))
    assert parts == [((*lo, 0.25), (*hi, 0.75), "wood")]
    assert footprint(parts + [((10.0, 20.0, 0.0), (10.5, 20.5, 2.0), "x")]) == (
        min(lo[0], 10.0), min(lo[1], 20.0), max(hi[0], 10.5), max(hi[1], 20.5), 2.0)
