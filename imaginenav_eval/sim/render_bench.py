"""Renderer throughput benchmark: single views and six-view panoramas per second at random poses."""

from __future__ import annotations

import math
import time

import numpy as np

from .mesh import MeshBuilder, SceneMesh
from .renderer import Renderer

PITCHES = (-math.pi / 6.0, 0.0, math.pi / 6.0)


def random_poses(mesh: SceneMesh, n: int, seed: int = 0, margin: float = 0.3) -> np.ndarray:
    """``n`` poses ``(x, y, yaw, pitch)``, uniform in the mesh's floor bounding box, pitch ±30°/0."""
    rng = np.random.default_rng(seed)
    lo = mesh.positions[:, :2].min(axis=0) + margin
    hi = mesh.positions[:, :2].max(axis=0) - margin
    xy = rng.uniform(lo, hi, size=(n, 2))
    yaw = rng.uniform(-math.pi, math.pi, size=n)
    pitch = rng.choice(PITCHES, size=n)
    return np.column_stack([xy, yaw, pitch])


def measure_render(
    mesh: SceneMesh,
    width: int = 128,
    height: int = 128,
    n_frames: int = 2000,
    n_panoramas: int = 300,
    seed: int = 0,
    poses=None,
    outputs=("rgb", "depth", "semantic"),
    warmup: int = 50,
    **renderer_kwargs,
) -> dict:
    """Time :meth:`Renderer.render` and :meth:`Renderer.render_panorama` with ``time.perf_counter``.

    Run it pinned to one core (``taskset -c 0``); llvmpipe renders in the calling thread.
    ``poses`` is an optional ``(n, 3)`` or ``(n, 4)`` array of ``(x, y, yaw[, pitch])``; by default
    random poses in the mesh's bounding box at pitch −30/0/+30° (see :func:`random_poses`). Poses
    are cycled when fewer than the frames asked for; ``renderer_kwargs`` go to :class:`Renderer`.
    Returns the measured rates and the set-up.
    """
    if poses is None:
        poses = random_poses(mesh, max(n_frames, n_panoramas, 1), seed)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[1] == 3:
        poses = np.column_stack([poses, np.zeros(len(poses))])
    pose_list = [tuple(float(v) for v in p) for p in poses]

    def pose(i):
        return pose_list[i % len(pose_list)]

    renderer = Renderer(mesh, width=width, height=height, **renderer_kwargs)
    try:
        for i in range(warmup):
            x, y, yaw, pitch = pose(i)
            renderer.render(x, y, yaw, pitch, outputs=outputs)
            if i % 10 == 0:
                renderer.render_panorama(x, y, yaw, pitch, outputs=outputs)

        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n_frames):
            x, y, yaw, pitch = pose(i)
            renderer.render(x, y, yaw, pitch, outputs=outputs)
        frame_s, frame_cpu_s = time.perf_counter() - t0, time.process_time() - c0

        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n_panoramas):
            x, y, yaw, pitch = pose(i)
            renderer.render_panorama(x, y, yaw, pitch, outputs=outputs)
        pano_s, pano_cpu_s = time.perf_counter() - t0, time.process_time() - c0
        device = renderer.device_info
    finally:
        renderer.close()

    def rate(n, seconds):
        return n / seconds if seconds > 0 else float("nan")

    return {
        "frames_per_s": rate(n_frames, frame_s),
        "panoramas_per_s": rate(n_panoramas, pano_s),
        # the same per second of this process's CPU time: less sensitive to other load
        "frames_per_cpu_s": rate(n_frames, frame_cpu_s),
        "panoramas_per_cpu_s": rate(n_panoramas, pano_cpu_s),
        "ms_per_frame": 1e3 * frame_s / max(n_frames, 1),
        "ms_per_panorama": 1e3 * pano_s / max(n_panoramas, 1),
        "n_frames": n_frames,
        "n_panoramas": n_panoramas,
        "resolution": [width, height],
        "outputs": list(outputs),
        "device": device,
        "triangles": mesh.num_triangles,
        "texture_filter": renderer.texture_filter,
    }


def checker_textures(n_layers: int = 8, size: int = 64, seed: int = 0) -> np.ndarray:
    """A deterministic ``(n_layers, size, size, 3)`` uint8 stack of tinted, noisy checkerboards."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    checker = ((xx // (size // 4) + yy // (size // 4)) % 2).astype(np.float32)
    layers = []
    for _ in range(n_layers):
        tint = rng.uniform(60, 230, size=3)
        noise = rng.uniform(-12, 12, size=(size, size, 1))
        img = tint * (0.75 + 0.25 * checker[..., None]) + noise
        layers.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.stack(layers)


def box_house(
    rooms=(3, 2),
    room_size=(4.0, 3.5),
    height: float = 2.8,
    wall: float = 0.1,
    objects_per_room: int = 10,
    seed: int = 0,
) -> SceneMesh:
    """A grid of box rooms with door gaps and box furniture, ~1,000 triangles for the defaults.

    A stand-in for the procedural houses when timing the renderer: walls, one floor and one
    ceiling quad per room (structure, instance 0) and furniture boxes (instances 1..n, categories
    cycling 1..6). Materials: 0 floor, 1 ceiling, 2 wall, 3.. objects.
    """
    rng = np.random.default_rng(seed)
    nx, ny = rooms
    sx, sy = room_size
    b = MeshBuilder()
    t = wall / 2.0
    for i in range(nx):
        for j in range(ny):
            x0, y0 = i * sx, j * sy
            b.add_box((x0, y0, -0.1), (x0 + sx, y0 + sy, 0.0), 0, faces=("+z",))
            b.add_box((x0, y0, height), (x0 + sx, y0 + sy, height + 0.1), 1, faces=("-z",))
    # walls along x (at y = j * sy) and along y (at x = i * sx), with a 0.9 m door gap inside
    for j in range(ny + 1):
        for i in range(nx):
            x0, x1, y = i * sx, (i + 1) * sx, j * sy
            inner = 0 < j < ny
            mid = (x0 + x1) / 2.0
            for a, c in ((x0, mid - 0.45), (mid + 0.45, x1)) if inner else ((x0, x1),):
                b.add_box((a - t, y - t, 0.0), (c + t, y + t, height), 2)
            if inner:
                b.add_box((mid - 0.45, y - t, 2.1), (mid + 0.45, y + t, height), 2)
    for i in range(nx + 1):
        for j in range(ny):
            y0, y1, x = j * sy, (j + 1) * sy, i * sx
            inner = 0 < i < nx
            mid = (y0 + y1) / 2.0
            for a, c in ((y0, mid - 0.45), (mid + 0.45, y1)) if inner else ((y0, y1),):
                b.add_box((x - t, a - t, 0.0), (x + t, c + t, height), 2)
            if inner:
                b.add_box((x - t, mid - 0.45, 2.1), (x + t, mid + 0.45, height), 2)
    instances = [{"id": 0, "category": "structure", "category_index": 0}]
    n_textures = 8
    for i in range(nx):
        for j in range(ny):
            for _ in range(objects_per_room):
                k = len(instances)
                w, d, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.6)
                cx = rng.uniform(i * sx + 0.2 + w / 2, (i + 1) * sx - 0.2 - w / 2)
                cy = rng.uniform(j * sy + 0.2 + d / 2, (j + 1) * sy - 0.2 - d / 2)
                faces = ("-x", "+x", "-y", "+y", "+z")
                b.add_box((cx - w / 2, cy - d / 2, 0.0), (cx + w / 2, cy + d / 2, h),
                          3 + k % (n_textures - 3), instance=k, faces=faces, tile=0.5)
                instances.append({"id": k, "category": f"cat{1 + k % 6}",
                                  "category_index": 1 + k % 6})
    names = ["floor", "ceiling", "wall"] + [f"object{m}" for m in range(n_textures - 3)]
    return b.build(checker_textures(n_textures, 64, seed), names, instances)


def main(argv=None) -> None:
    import argparse
    import json

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--panoramas", type=int, default=300)
    p.add_argument("--objects-per-room", type=int, default=10)
    p.add_argument("--rooms", type=int, nargs=2, default=(3, 2), metavar=("NX", "NY"))
    p.add_argument("--texture-filter", default="bilinear_mip")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    mesh = box_house(tuple(args.rooms), objects_per_room=args.objects_per_room, seed=args.seed)
    result = measure_render(mesh, args.width, args.height, args.frames, args.panoramas, args.seed,
                            texture_filter=args.texture_filter)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
