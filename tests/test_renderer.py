"""Behaviour of the headless renderer: depth geometry, ids, orientation, panoramas, determinism."""

from __future__ import annotations

import math
import multiprocessing
import sys
import threading

import numpy as np
import pytest

from imaginenav_eval.sim.mesh import MeshBuilder
from imaginenav_eval.sim.render_bench import box_house, measure_render
from imaginenav_eval.sim.renderer import Renderer

ROOM_X, ROOM_Y, ROOM_H, WALL = 6.0, 4.0, 2.5, 0.2
DEG = math.pi / 180.0
# object 1 (category 3): low box left of a camera at y = 2 looking along +x;
# object 2 (category 5): high box to its right
OBJECT_1 = ((3.0, 2.6, 0.0), (3.6, 3.2, 1.5))
OBJECT_2 = ((3.0, 0.8, 1.6), (3.6, 1.4, 2.0))


def noise_textures(n_layers=4, size=16, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n_layers, size, size, 3), dtype=np.uint8)


def room_mesh(textures=None, objects=True):
    """A closed 6 x 4 m room, 2.5 m high, walls/floor/ceiling 0.2 m thick, with two boxes."""
    b = MeshBuilder()
    b.add_box((-WALL, -WALL, -WALL), (ROOM_X + WALL, ROOM_Y + WALL, 0.0), 0)  # floor
    b.add_box((-WALL, -WALL, ROOM_H), (ROOM_X + WALL, ROOM_Y + WALL, ROOM_H + WALL), 1)  # ceiling
    b.add_box((-WALL, -WALL, 0.0), (0.0, ROOM_Y + WALL, ROOM_H), 2)  # west wall, inner face x = 0
    b.add_box((ROOM_X, -WALL, 0.0), (ROOM_X + WALL, ROOM_Y + WALL, ROOM_H), 2)  # east, x = 6
    b.add_box((0.0, -WALL, 0.0), (ROOM_X, 0.0, ROOM_H), 2)  # south, y = 0
    b.add_box((0.0, ROOM_Y, 0.0), (ROOM_X, ROOM_Y + WALL, ROOM_H), 2)  # north, y = 4
    instances = [{"id": 0, "category": "structure", "category_index": 0}]
    if objects:
        b.add_box(*OBJECT_1, 3, instance=1)
        b.add_box(*OBJECT_2, 3, instance=2)
        instances += [{"id": 1, "category": "chair", "category_index": 3},
                      {"id": 2, "category": "picture", "category_index": 5}]
    textures = noise_textures() if textures is None else textures
    return b.build(textures, ["floor", "ceiling", "wall", "object"], instances)


@pytest.fixture(scope="module")
def room():
    return room_mesh()


@pytest.fixture(scope="module")
def renderer(room):
    with Renderer(room) as r:
        yield r


def pixel_rays(width, height, hfov_deg, yaw, pitch):
    """Per-pixel ray directions (H, W, 3) scaled so that their component along the optical axis
    is 1: a hit at ray parameter s has z-depth s. Row 0 is the top, column 0 the left."""
    tan_h = math.tan(hfov_deg * DEG / 2.0)
    tan_v = tan_h * height / width
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    forward = np.array([cy * cp, sy * cp, sp])
    right = np.array([sy, -cy, 0.0])
    up = np.cross(right, forward)
    a = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * tan_h
    b = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * tan_v
    return forward + a[None, :, None] * right + b[:, None, None] * up


def hit_points(r: Renderer, x, y, yaw, pitch, raw_depth, camera_height=None):
    eye = np.array([x, y, r.camera_height if camera_height is None else camera_height])
    return eye + raw_depth[..., None] * pixel_rays(r.width, r.height, r.hfov_deg, yaw, pitch)


@pytest.mark.parametrize("pitch_deg", [-30.0, 0.0, 30.0])
@pytest.mark.parametrize("size,hfov", [((128, 128), 79.0), ((65, 49), 90.0)])
def test_wall_depth_matches_geometry(room, pitch_deg, size, hfov):
    width, height = size
    x, y, yaw, pitch = 4.8, 2.0, 0.0, pitch_deg * DEG
    with Renderer(room, width=width, height=height, hfov_deg=hfov) as r:
        out = r.render(x, y, yaw, pitch, outputs=("raw_depth", "depth", "semantic"))
    rays = pixel_rays(width, height, hfov, yaw, pitch)
    expected = (ROOM_X - x) / rays[..., 0]  # z-depth of the east wall's inner face x = 6
    hit = np.array([x, y, 0.88]) + expected[..., None] * rays
    on_wall = (hit[..., 1] > 0.05) & (hit[..., 1] < ROOM_Y - 0.05)
    on_wall &= (hit[..., 2] > 0.05) & (hit[..., 2] < ROOM_H - 0.05) & (expected > 0)
    ci, cj = height // 2, width // 2
    centre = (slice(ci - 1 + height % 2, ci + 1), slice(cj - 1 + width % 2, cj + 1))
    assert on_wall[centre].all()
    assert np.abs(out["raw_depth"][centre] - expected[centre]).max() < 0.01
    assert np.abs(out["raw_depth"][on_wall] - expected[on_wall]).max() < 0.001
    assert on_wall.mean() > 0.3
    assert (out["instance"][on_wall] == 0).all()
    np.testing.assert_array_equal(out["depth"], np.clip(out["raw_depth"], 0.5, 5.0))


@pytest.mark.parametrize("yaw", [0.7, -2.3])
def test_depth_is_z_depth_for_any_heading(renderer, yaw):
    x, y, pitch = 3.0, 2.0, 10.0 * DEG
    out = renderer.render(x, y, yaw, pitch, outputs=("raw_depth", "semantic"))
    hit = hit_points(renderer, x, y, yaw, pitch, out["raw_depth"])
    # every structure pixel lies on one of the six room planes
    planes = np.stack([np.abs(hit[..., k] - value) for k, value in
                       ((0, 0.0), (0, ROOM_X), (1, 0.0), (1, ROOM_Y), (2, 0.0), (2, ROOM_H))])
    structure = out["instance"] == 0
    assert structure.mean() > 0.5
    assert np.quantile(planes.min(axis=0)[structure], 0.99) < 0.01


def test_depth_clipping(renderer):
    far = renderer.render(0.3, 2.0, 0.0, outputs=("depth", "raw_depth"))  # east wall 5.7 m ahead
    near = renderer.render(0.3, 2.0, math.pi, outputs=("depth", "raw_depth"))  # west wall 0.3 m
    c = (slice(63, 65), slice(63, 65))
    assert (far["depth"][c] == 5.0).all() and abs(far["raw_depth"][c].mean() - 5.7) < 0.01
    assert (near["depth"][c] == 0.5).all() and abs(near["raw_depth"][c].mean() - 0.3) < 0.01
    for out in (far, near):
        assert out["depth"].dtype == np.float32 and out["depth"].shape == (128, 128)
        assert out["depth"].min() >= 0.5 and out["depth"].max() <= 5.0
    only_depth = renderer.render(0.3, 2.0, 0.0, outputs=("depth",))
    assert set(only_depth) == {"depth"}
    np.testing.assert_array_equal(only_depth["depth"], far["depth"])


def test_nothing_hit_is_far():
    b = MeshBuilder()
    b.add_quad([(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], (0, 0, 1),
               [(0, 0), (1, 0), (1, 1), (0, 1)], 0)
    floor_only = b.build(noise_textures(1), ["floor"], [{"id": 0, "category_index": 0}])
    with Renderer(floor_only) as r:
        out = r.render(0.0, 0.0, 0.0, 0.0, outputs=("rgb", "depth", "raw_depth", "semantic"))
    assert np.isinf(out["raw_depth"][0]).all() and (out["depth"][0] == 5.0).all()
    assert (out["rgb"][0] == 0).all() and (out["instance"] == 0).all()
    assert np.isfinite(out["raw_depth"][-1]).all()
    empty = MeshBuilder().build(noise_textures(1), ["none"], [{"id": 0, "category_index": 0}])
    with Renderer(empty, width=16, height=8) as r:
        pano = r.render_panorama(0.0, 0.0, 0.0, outputs=("rgb", "depth", "semantic"))
    assert (pano["depth"] == 5.0).all() and (pano["rgb"] == 0).all()
    assert (pano["semantic"] == 0).all()


def test_instance_and_semantic(renderer, room):
    out = renderer.render(1.0, 2.9, 0.0)  # object 1's face x = 3.0 straight ahead, 2 m away
    c = (slice(63, 65), slice(63, 65))
    assert (out["instance"][c] == 1).all() and (out["semantic"][c] == 3).all()
    assert abs(out["depth"][c].mean() - 2.0) < 0.01
    assert out["instance"].dtype == np.int32 and out["semantic"].dtype == np.int32
    assert set(np.unique(out["instance"])) <= {0, 1, 2}
    np.testing.assert_array_equal(out["semantic"], room.instance_to_category()[out["instance"]])
    assert (out["semantic"][out["instance"] == 0] == 0).all()


def test_image_orientation(renderer):
    out = renderer.render(1.0, 2.0, 0.0, outputs=("semantic",))
    rows, cols = np.nonzero(out["instance"] == 1)  # left of the camera, low
    assert len(cols) and cols.max() < 64
    rows, cols = np.nonzero(out["instance"] == 2)  # right of the camera, above its height
    assert len(cols) and cols.min() >= 64 and rows.max() < 64
    # turned around (looking along -x from the far end), object 1 is on the right
    out = renderer.render(5.0, 2.0, math.pi, outputs=("semantic",))
    cols = np.nonzero(out["instance"] == 1)[1]
    assert len(cols) and cols.min() >= 64


def test_pitch_up_shows_more_ceiling(renderer):
    x, y, yaw = 3.0, 2.0, 0.0
    ceiling, floor = [], []
    for pitch in (-30 * DEG, 0.0, 30 * DEG):
        out = renderer.render(x, y, yaw, pitch, outputs=("rgb", "raw_depth", "semantic"))
        z = hit_points(renderer, x, y, yaw, pitch, out["raw_depth"])[..., 2]
        ceiling.append(np.abs(z - ROOM_H) < 0.01)
        floor.append(np.abs(z) < 0.01)
        if ceiling[-1].any():  # the ceiling is lit, not black
            assert out["rgb"][ceiling[-1]].mean() > 20
    counts = [c.sum() for c in ceiling]
    assert counts[0] < counts[1] < counts[2]
    assert floor[0].sum() > floor[1].sum() > floor[2].sum()
    assert (np.nonzero(ceiling[1])[0] < 64).all()  # at pitch 0 the ceiling is in the top rows
    assert (np.nonzero(floor[1])[0] >= 64).all()


def test_lighting_differs_per_face_direction():
    flat = np.full((4, 8, 8, 3), 200, np.uint8)
    with Renderer(room_mesh(flat, objects=False)) as r:
        colours = set()
        for pitch in (-30 * DEG, 0.0, 30 * DEG):
            pano = r.render_panorama(3.0, 2.0, 0.2, pitch, outputs=("rgb",))
            colours |= {tuple(c) for c in pano["rgb"].reshape(-1, 3)}
    # four walls, floor and ceiling, each facing its own way: six shades, none of them dark
    assert len(colours) == 6
    assert min(c[0] for c in colours) > 60


def test_determinism_across_calls_and_renderers(room):
    pose = (2.2, 1.3, 0.9, -30 * DEG)
    outputs = ("rgb", "depth", "raw_depth", "semantic")
    a = Renderer(room)
    first = a.render(*pose, outputs=outputs)
    with Renderer(box_house(rooms=(1, 1), objects_per_room=3), width=64, height=48) as other:
        other.render(1.0, 1.0, 0.3, 0.5)  # different state in the shared context in between
    second = a.render(*pose, outputs=outputs)
    b = Renderer(room)
    third = b.render(*pose, outputs=outputs)
    for key in outputs + ("instance",):
        np.testing.assert_array_equal(first[key], second[key])
        np.testing.assert_array_equal(first[key], third[key])
    assert first["rgb"].std() > 5  # really textured
    a.close()
    b.close()


@pytest.mark.parametrize("pose", [(3.0, 2.0, 0.3, 0.0, None), (1.5, 1.0, -2.0, 30 * DEG, None),
                                  (4.0, 3.0, 1.0, -30 * DEG, 1.2)])
def test_panorama_views_equal_single_renders(renderer, pose):
    x, y, yaw, pitch, height = pose
    outputs = ("rgb", "depth", "raw_depth", "semantic")
    pano = renderer.render_panorama(x, y, yaw, pitch, camera_height=height, outputs=outputs)
    assert pano["rgb"].shape == (6, 128, 128, 3) and pano["depth"].shape == (6, 128, 128)
    assert pano["semantic"].shape == (6, 128, 128) and pano["instance"].dtype == np.int32
    for i in range(6):
        view = renderer.render(x, y, yaw + i * math.pi / 3, pitch, camera_height=height,
                               outputs=outputs)
        for key, value in view.items():
            assert np.array_equal(pano[key][i], value), (i, key)
    assert not np.array_equal(pano["rgb"][0], pano["rgb"][1])


def test_camera_height(renderer):
    # looking straight down is not possible; at pitch -30 the floor hit moves with the height
    lo = renderer.render(3.0, 2.0, 0.0, -30 * DEG, camera_height=0.5, outputs=("raw_depth",))
    hi = renderer.render(3.0, 2.0, 0.0, -30 * DEG, camera_height=1.0, outputs=("raw_depth",))
    c = (slice(63, 65), slice(63, 65))
    assert abs(lo["raw_depth"][c].mean() - 1.0) < 0.01  # 0.5 / sin 30°
    assert abs(hi["raw_depth"][c].mean() - 2.0) < 0.01


def test_many_renderers_and_close(room):
    reference = Renderer(room).render(3.0, 2.0, 0.5)["rgb"]
    for i in range(25):
        r = Renderer(room, width=32 + i, height=24 + i)
        assert r.render(3.0, 2.0, 0.5)["rgb"].shape == (24 + i, 32 + i, 3)
        r.close()
        r.close()  # idempotent
    r = Renderer(room)
    np.testing.assert_array_equal(r.render(3.0, 2.0, 0.5)["rgb"], reference)
    r.close()
    np.testing.assert_array_equal(r.render(3.0, 2.0, 0.5)["rgb"], reference)  # re-uploads
    assert isinstance(r.device_info, str) and r.device_info
    r.close()
    with pytest.raises(ValueError):
        r.render(3.0, 2.0, 0.5, outputs=("normals",))


def _render_in_child(renderer, queue):
    queue.put(renderer.render(3.0, 2.0, 0.5, outputs=("rgb", "depth"))["rgb"])


@pytest.mark.skipif(sys.platform != "linux", reason="fork start method")
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_forked_child_makes_its_own_context(renderer):
    reference = renderer.render(3.0, 2.0, 0.5)["rgb"]  # the parent has a live context
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_render_in_child, args=(renderer, queue))
    child.start()
    image = queue.get(timeout=60)
    child.join(timeout=60)
    assert child.exitcode == 0
    np.testing.assert_array_equal(image, reference)
    np.testing.assert_array_equal(renderer.render(3.0, 2.0, 0.5)["rgb"], reference)


def test_missing_egl_gives_clear_error(room, monkeypatch):
    monkeypatch.setenv("IMAGINENAV_EGL_DEVICE", "99")  # no such EGL device
    errors = []

    def attempt():  # a new thread gets a new context, so the cached one is not used
        try:
            Renderer(room, backend="egl").render(1.0, 1.0, 0.0)
        except RuntimeError as e:
            errors.append(str(e))

    t = threading.Thread(target=attempt)
    t.start()
    t.join()
    assert len(errors) == 1 and "\n" not in errors[0]
    assert "libegl1 libgl1-mesa-dri" in errors[0]


def test_measure_render_measures():
    result = measure_render(box_house(rooms=(2, 1), objects_per_room=4), width=64, height=64,
                            n_frames=40, n_panoramas=5, warmup=5)
    assert result["frames_per_s"] > 0 and result["panoramas_per_s"] > 0
    assert result["resolution"] == [64, 64] and result["triangles"] > 100
    assert isinstance(result["device"], str) and result["device"]


def test_texture_filters(room):
    images = {}
    for name in ("trilinear", "bilinear_mip", "bilinear"):
        with Renderer(room, width=64, height=64, texture_filter=name) as r:
            out = r.render(3.0, 2.0, 0.4, -30 * DEG, outputs=("rgb", "raw_depth"))
        images[name] = out
        assert set(out) == {"rgb", "raw_depth"}
    # filtering changes the colours, never the geometry
    np.testing.assert_array_equal(images["trilinear"]["raw_depth"], images["bilinear"]["raw_depth"])
    assert not np.array_equal(images["trilinear"]["rgb"], images["bilinear"]["rgb"])
    with pytest.raises(ValueError):
        Renderer(room, texture_filter="anisotropic")


def test_a_second_house_renders_as_in_a_fresh_context():
    """Renderers of one thread share the shader program, textures and render targets (a new house
    uploads only its buffers) and make each floor cell's draw list on first use: a second house's
    frames, over many cells, equal those of a renderer alone in a new thread (a new GL context)."""
    from imaginenav_eval.sim.house_generator import generate_house

    first, second = generate_house(3), generate_house(5)
    poses = [(*xy, yaw, pitch) for xy, yaw, pitch in zip(second.navgrid.sample_navigable(np.random.default_rng(0), 12),
                                                         np.linspace(-3, 3, 12), [0.0, 0.5, -0.5] * 4)]
    outputs = ("rgb", "raw_depth", "semantic")

    def frames(house, order):
        with Renderer(house.mesh, width=48, height=40) as r:
            views = {i: r.render(*poses[i], outputs=outputs) for i in order}
            return [views[i] for i in range(len(poses))] + [r.render_panorama(*poses[0], outputs=outputs)]

    frames(first, range(len(poses)))  # the first house of this thread's context
    reused = frames(second, range(len(poses)))
    fresh = []  # cells met in the other order: their draw lists are made and uploaded in another order
    t = threading.Thread(target=lambda: fresh.append(frames(second, reversed(range(len(poses))))))
    t.start()
    t.join()
    assert len(fresh) == 1 and len(reused) == len(poses) + 1
    for a, b in zip(reused, fresh[0]):
        for key in outputs:
            np.testing.assert_array_equal(a[key], b[key])
    assert len({r["rgb"].tobytes() for r in reused[:-1]}) == len(poses)
