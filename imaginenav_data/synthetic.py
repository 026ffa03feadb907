"""Synthetic but structured trajectories (for the benchmark and tests; no simulator needed).

An agent does a random walk of Habitat actions (MoveAhead 0.25 m, turns of 30 degrees). The RGB
frame is a smooth function of the pose (hue bands that rotate with the heading, stripes that
slide with position, a floor gradient, a little noise); the depth map is a floor plane plus a
wall whose distance swings with the heading, so some frames face a near wall (low mean depth)
and the depth filter has something to drop.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, Episode

STEP_M = 0.25
TURN_RAD = math.radians(30.0)


def random_actions(rng: np.random.Generator, n: int, p=(0.85, 0.075, 0.075)) -> np.ndarray:
    acts = rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT], size=n, p=p).astype(np.int64)
    if n:
        acts[-1] = STOP
    return acts


def integrate_actions(actions, start=(0.0, 0.0, math.pi / 2)) -> np.ndarray:
    """Poses (T, 3): pose[0] = start, pose[t+1] = pose[t] after actions[t]."""
    n = len(actions)
    pose = np.zeros((n, 3))
    x, y, yaw = start
    for t in range(n):
        pose[t] = (x, y, yaw)
        a = actions[t]
        if a == MOVE_FORWARD:
            x += STEP_M * math.cos(yaw)
            y += STEP_M * math.sin(yaw)
        elif a == TURN_LEFT:
            yaw += TURN_RAD
        elif a == TURN_RIGHT:
            yaw -= TURN_RAD
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return pose


def render(pose, height: int, width: int, rng: np.random.Generator | None = None):
    """(rgb uint8 (H, W, 3), depth float32 (H, W) metres) for one pose."""
    x, y, yaw = (float(v) for v in pose)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    u = xx / max(width - 1, 1) - 0.5
    v = yy / max(height - 1, 1)
    hue = (yaw / (2 * math.pi) + 0.5 + 0.25 * u) % 1.0
    stripes = 0.5 + 0.5 * np.sin(2 * math.pi * (6 * u + 2.0 * x + 1.3 * y))
    r = 0.55 + 0.45 * np.cos(2 * math.pi * hue)
    g = 0.55 + 0.45 * np.cos(2 * math.pi * (hue - 1 / 3))
    b = 0.55 + 0.45 * np.cos(2 * math.pi * (hue - 2 / 3))
    shade = 0.6 + 0.4 * stripes
    floor = v > 0.55
    rgb = np.stack([r, g, b], axis=-1) * shade[..., None]
    rgb[floor] = (0.45 + 0.3 * v[floor, None]) * np.array([0.8, 0.7, 0.55], np.float32)
    rgb = rgb * 255.0
    if rng is not None:
        rgb += rng.normal(0, 3.0, rgb.shape).astype(np.float32)
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    wall = 0.6 + 4.4 * math.sqrt(0.5 + 0.5 * math.sin(3 * yaw + 0.7 * x - 0.4 * y))
    depth = np.full((height, width), wall, np.float32) * (1.0 + 0.15 * np.abs(u))
    cam_h = 0.88
    below = np.maximum(v - 0.5, 1e-3)
    floor_d = cam_h / (below * 1.2)
    depth = np.minimum(depth, floor_d).astype(np.float32)
    return rgb, depth


def synthetic_episode(index: int, *, n_frames: int = 100, height: int = 128, width: int = 128, seed: int = 0,
                      scene_id: str | None = None, scenes: int = 8) -> Episode:
    """One deterministic synthetic episode (index + seed → same data)."""
    rng = np.random.default_rng([seed, index])
    actions = random_actions(rng, n_frames)
    start = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)), float(rng.uniform(-math.pi, math.pi)))
    pose = integrate_actions(actions, start)
    rgb = np.empty((n_frames, height, width, 3), np.uint8)
    depth = np.empty((n_frames, height, width), np.float32)
    for t in range(n_frames):
        rgb[t], depth[t] = render(pose[t], height, width, rng)
    return Episode.from_arrays(
        f"synth_{index:05d}",
        scene_id if scene_id is not None else f"scene_{index % scenes:03d}",
        rgb,
        depth,
        pose,
        actions,
        goal={"type": "objectnav", "category": ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")[index % 6]},
        success=bool(index % 3 != 0),
        info={"generator": "imaginenav_data.synthetic", "seed": seed},
    )
