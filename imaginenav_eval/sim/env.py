"""A small gym-like navigation environment over a grid house (Habitat ObjectNav semantics).

    env = NavEnv()                      # 128x128, HFOV 79, camera 0.88 m, 500 steps
    obs = env.reset(episode)            # an Episode from imaginenav_eval.sim.episodes
    obs, reward, done, info = env.step(MOVE_FORWARD)
    views = env.panorama()              # 6 views, view i at heading + 60 deg * i (turning left)
    frame = env.render_at((x, y, yaw), pitch=0.0)

Observations: ``rgb`` uint8 (H, W, 3), ``depth`` float32 (H, W) metres (z-depth clipped to the
sensor range), ``semantic`` int32 category index and ``instance`` int32 instance id maps,
``pose`` (x, y, yaw) in the floor frame, ``gps`` = (lateral right, forward) metres relative to
the episode start and ``compass`` = heading change since the start (+left, radians) — the same
convention as Where2Imagine targets (:mod:`imaginenav_data.poses`); ``pitch`` radians;
``objectgoal`` the goal's category index; ``instance_imagegoal`` (InsINav only) the goal image.

Actions (Habitat's): STOP, MOVE_FORWARD 0.25 m, TURN_LEFT / TURN_RIGHT 30°, LOOK_UP / LOOK_DOWN
30° (pitch kept within ±60°). Moving into an obstacle slides along it and counts a collision.
An episode ends on STOP or after ``max_steps`` actions.

Noise (``SimOptions.noise``, :mod:`imaginenav_eval.sim.noise`; none by default): actuation errors in
:meth:`NavEnv.step` (and no sliding), sensor noise on the agent's observations and panoramas (never
on :meth:`NavEnv.render_at`, the privileged oracle's views, nor on the InsINav goal image), and the
odometry estimate as ``gps``/``compass`` (``pose`` stays the true pose; the runner strips it). Each
episode's noise is seeded from ``NavEnv.noise_seed`` (the run's seed) and the episode's identity.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from imaginenav_data.poses import relative_pose, wrap_angle
from imaginenav_data.schema import ACTION_NAMES, LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.sim import CAMERA_HEIGHT, DEPTH_RANGE, HFOV_DEG
from imaginenav_eval.sim.house import House, parse_scene_id
from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_eval.sim.noise import NoiseOptions, actuation_error, sensor_noise


@dataclasses.dataclass
class SimOptions:
    width: int = 128
    height: int = 128
    hfov_deg: float = HFOV_DEG
    camera_height: float = CAMERA_HEIGHT
    depth_range: tuple[float, float] = DEPTH_RANGE
    forward_step: float = 0.25
    turn_deg: float = 30.0
    tilt_deg: float = 30.0
    max_pitch_deg: float = 60.0
    max_steps: int = 500
    success_distance: float = 0.1  # to the goal's view points (which lie within 1 m of it)
    pointnav_success_distance: float = 0.2  # Habitat's PointNav radius
    outputs: tuple[str, ...] = ("rgb", "depth", "semantic")
    noise: NoiseOptions = dataclasses.field(default_factory=NoiseOptions)


class HouseCache:
    """Keeps a few recently used houses (and their renderers) alive between episodes, keyed by
    (preset, seed)."""

    def __init__(self, size: int = 4):
        self.size = size
        self._houses: dict[tuple[str, int], House] = {}

    def get(self, seed: int, preset: str = "standard") -> House:
        key = (preset, int(seed))
        h = self._houses.pop(key, None)
        if h is None:
            h = generate_house(int(seed), preset)
        self._houses[key] = h
        while len(self._houses) > self.size:
            self._houses.pop(next(iter(self._houses)))
        return h


class NavEnv:
    def __init__(self, config: SimOptions | None = None, render: bool = True, **overrides):
        self.config = dataclasses.replace(config or SimOptions(), **overrides)
        self.render_enabled = render
        self._houses = HouseCache()
        self._renderers: dict[str, object] = {}
        self.house: House | None = None
        self.episode = None
        self.goal_field: np.ndarray | None = None
        self.noise_seed = 0  # the run's seed: each episode's noise streams come from it and the episode's ids
        self._noise = None if self.config.noise.is_none else self.config.noise
        self._streams = None
        self._pool = None  # (seed, NormalPool) of the sensor noise
        self._odometry = None
        self.last_actuation_error = None  # (forward m, lateral m, rotation rad) of the last step, noise on

    # ------------------------------------------------------------------ set-up
    def load_house(self, house_or_seed) -> House:
        """A House, a seed (standard preset) or a scene id (``grid-large/house_000007.glb``)."""
        if isinstance(house_or_seed, House):
            house = house_or_seed
        elif isinstance(house_or_seed, str):
            preset, seed = parse_scene_id(house_or_seed)
            house = self._houses.get(seed, preset)
        else:
            house = self._houses.get(int(house_or_seed))
        self.house = house
        return house

    @property
    def renderer(self):
        from imaginenav_eval.sim.renderer import Renderer

        key = self.house.scene_id
        r = self._renderers.get(key)
        if r is None:
            for old in list(self._renderers):
                if old != key:
                    self._renderers.pop(old).close()
            c = self.config
            r = Renderer(self.house.mesh, width=c.width, height=c.height, hfov_deg=c.hfov_deg,
                         camera_height=c.camera_height, depth_range=c.depth_range)
            self._renderers[key] = r
        return r

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # ------------------------------------------------------------------ episode
    def reset(self, episode, start_pose=None):
        """Start ``episode`` (from :mod:`imaginenav_eval.sim.episodes`); returns observations."""
        from imaginenav_eval.sim.episodes import goal_distance_field

        self.load_house(episode.scene_id)
        self.episode = episode
        pose = np.asarray(start_pose if start_pose is not None else episode.start_pose, np.float64)
        self._check_pose(pose, "start pose")
        self.pose = pose.copy()
        self.start_pose = pose.copy()
        self.pitch = 0.0
        self.steps = 0
        self.collisions = 0
        self.path_length = 0.0
        self.done = False
        self.called_stop = False
        self.goal_field = goal_distance_field(self.house, episode)
        self.start_distance = float(episode.geodesic_distance)
        self.trajectory = [self.pose.copy()]
        self._last_dtg = self.distance_to_goal()
        self._goal_image = None
        if self._noise is not None:
            from imaginenav_eval.sim.noise import Odometry, episode_streams

            self._streams = episode_streams(self.noise_seed, episode.scene_id, episode.episode_id)
            n = self._noise
            if n.sensors:  # windows of a block of normals drawn once per run seed, at offsets from this episode
                from imaginenav_eval.sim.noise import NormalPool, NormalSource

                if self._pool is None or self._pool[0] != self.noise_seed:
                    self._pool = (self.noise_seed, NormalPool(self.noise_seed))
                self._streams["source"] = NormalSource(self._streams["sensors"], self._pool[1])
            self._odometry = None if n.odometry == "true" else Odometry(n.odometry, n.odometry_sigma,
                                                                         self._streams["odometry"])
            if self._odometry is not None:
                self._odometry.reset(self.pose)
        return self.observe()

    def _check_pose(self, pose, what):
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise ValueError(f"{self.house.scene_id}: {what} must be 3 finite numbers (x, y, yaw), got {pose.tolist()}")
        x0, y0, x1, y1 = self.house.bounds
        if not (x0 <= pose[0] <= x1 and y0 <= pose[1] <= y1):
            raise ValueError(
                f"{self.house.scene_id}: {what} ({pose[0]:.2f}, {pose[1]:.2f}) is outside the house "
                f"bounds x∈[{x0:.1f}, {x1:.1f}], y∈[{y0:.1f}, {y1:.1f}]"
            )

    def distance_to_goal(self, pose=None) -> float:
        p = self.pose if pose is None else pose
        return self.house.navgrid.lookup(self.goal_field, p[0], p[1])

    def step(self, action: int):
        if self.done:
            raise RuntimeError("episode is over: call reset() first")
        action = int(action)
        if not 0 <= action < len(ACTION_NAMES):
            raise ValueError(f"unknown action {action}; valid: {dict(enumerate(ACTION_NAMES))}")
        c = self.config
        collided = False
        self.steps += 1
        n = self._noise
        noisy = n is not None and (n.actuation != "none" or not n.sliding or self._odometry is not None)
        if noisy:
            self.last_actuation_error = None
        if action == STOP:
            self.called_stop = True
            self.done = True
        elif action in (LOOK_UP, LOOK_DOWN):
            sign = 1.0 if action == LOOK_UP else -1.0
            lim = math.radians(c.max_pitch_deg)
            self.pitch = float(np.clip(self.pitch + sign * math.radians(c.tilt_deg), -lim, lim))
        elif noisy:
            collided = self._noisy_motion(action)
        elif action == MOVE_FORWARD:
            x, y, yaw = self.pose
            nx, ny, collided = self.house.navgrid.try_move(x, y, c.forward_step * math.cos(yaw),
                                                           c.forward_step * math.sin(yaw))
            self.path_length += math.hypot(nx - x, ny - y)
            self.pose = np.array([nx, ny, yaw])
            self.collisions += int(collided)
        elif action in (TURN_LEFT, TURN_RIGHT):
            sign = 1.0 if action == TURN_LEFT else -1.0
            self.pose = np.array([self.pose[0], self.pose[1],
                                  wrap_angle(self.pose[2] + sign * math.radians(c.turn_deg))])
        if noisy and self._odometry is not None and action in (STOP, LOOK_UP, LOOK_DOWN):
            self._odometry.update((0.0, 0.0), self.pose, 0.0, 0.0)  # no motion: the estimate's step is empty
        self.trajectory.append(self.pose.copy())
        if self.steps >= c.max_steps:
            self.done = True
        dtg = self.distance_to_goal()
        success = bool(self.called_stop and dtg <= self.success_distance)
        # Habitat-style shaped reward: progress on the geodesic, a slack penalty, a success bonus
        progress = (self._last_dtg - dtg) if math.isfinite(dtg) and math.isfinite(self._last_dtg) else 0.0
        reward = progress - 0.01 + (2.5 if success else 0.0)
        self._last_dtg = dtg
        info = {"collided": collided, "distance_to_goal": dtg, "steps": self.steps}
        if self.done:
            info["metrics"] = self.metrics()
        return self.observe(), reward, self.done, info

    def _noisy_motion(self, action: int) -> bool:
        """``step``'s MOVE_FORWARD / TURN under actuation noise, no sliding or noisy odometry (which it
        updates); returns ``collided``. (Python floats throughout and the grid's scalar tests, the same
        arithmetic as the noise-free path's numpy tests: this runs every step.)"""
        c, n = self.config, self._noise
        x, y, yaw = self.pose.tolist()
        collided = False
        turn = 0.0 if action == MOVE_FORWARD else (1.0 if action == TURN_LEFT else -1.0) * math.radians(c.turn_deg)
        fwd = c.forward_step if action == MOVE_FORWARD else 0.0
        commanded = (fwd, turn)
        ef = el = er = 0.0
        if n.actuation != "none":
            err = actuation_error(self._streams["actuation"], "move" if action == MOVE_FORWARD else "turn",
                                  n.actuation_multiplier)
            err[2] *= 1.0 if turn >= 0 else -1.0  # both turn directions overshoot on average
            self.last_actuation_error = err
            ef, el, er = err.tolist()
        f, lat = fwd + ef, el
        dx = f * math.cos(yaw) + lat * math.sin(yaw)  # lateral error: to the agent's right
        dy = f * math.sin(yaw) - lat * math.cos(yaw)
        nx, ny = x, y
        if dx or dy:
            grid = self.house.navgrid
            if math.hypot(dx, dy) < grid.resolution / 2:  # a turn's shift: segment_free tests the two ends
                free = grid.point_free(x, y) and grid.point_free(x + dx, y + dy)
            else:
                free = grid.segment_clear(x, y, x + dx, y + dy)
            if free:
                nx, ny = x + dx, y + dy
            elif n.sliding:
                nx, ny, collided = grid.try_move(x, y, dx, dy)
            else:  # no sliding (Habitat's 2020 PointNav challenge): a colliding move stays put
                collided = True
        moved = math.hypot(nx - x, ny - y)
        self.path_length += moved
        self.collisions += int(collided)
        dyaw = turn + er
        turned = abs(dyaw)
        self.pose = np.array([nx, ny, wrap_angle(yaw + dyaw) if dyaw else yaw])
        if self._odometry is not None:
            self._odometry.update(commanded, self.pose, moved, turned)
        return collided

    @property
    def odometry_pose(self) -> np.ndarray:
        """The floor-frame pose the agent's GPS+compass report (the true pose unless odometry is noisy)."""
        return self.pose.copy() if self._odometry is None else self._odometry.pose.copy()

    @property
    def true_odometry(self) -> bool:
        """Whether GPS+compass report the true pose."""
        return self._odometry is None

    def metrics(self) -> dict:
        from imaginenav_eval.sim.metrics import episode_metrics

        return episode_metrics(
            called_stop=self.called_stop,
            distance_to_goal=self.distance_to_goal(),
            start_distance=self.start_distance,
            path_length=self.path_length,
            steps=self.steps,
            collisions=self.collisions,
            success_distance=self.success_distance,
        )

    @property
    def success_distance(self) -> float:
        c = self.config
        return c.pointnav_success_distance if self.episode.task == "pointnav" else c.success_distance

    # ------------------------------------------------------------------ sensing
    def observe(self) -> dict:
        obs = {}
        if self.render_enabled:
            obs.update(self._sensor_noise(self.render_at(self.pose, self.pitch)))
        rel = relative_pose(self.start_pose, self.pose if self._odometry is None else self._odometry.pose)
        obs["pose"] = self.pose.copy()
        obs["pitch"] = self.pitch
        obs["gps"] = rel[:2].astype(np.float32)
        obs["compass"] = np.float32(rel[2])
        ep = self.episode
        if ep is not None:
            from imaginenav_eval.sim.objects import CATEGORY_INDEX

            if ep.object_category is not None:
                obs["objectgoal"] = CATEGORY_INDEX[ep.object_category]
            if ep.task == "insinav" and self.render_enabled:
                obs["instance_imagegoal"] = self.goal_image()
        return obs

    def goal_image(self) -> np.ndarray:
        if self._goal_image is None:
            ep = self.episode
            self._goal_image = self.render_at(ep.goal_image_pose, 0.0, outputs=("rgb",))["rgb"]
        return self._goal_image

    def render_at(self, pose, pitch: float = 0.0, outputs=None) -> dict:
        """Render at any pose (x, y, yaw) — not only the agent's (oracle imagination uses this)."""
        pose = np.asarray(pose, np.float64)
        self._check_pose(pose, "render pose")
        return self.renderer.render(pose[0], pose[1], pose[2], pitch=pitch, outputs=outputs or self.config.outputs)

    def panorama(self, pose=None, pitch: float = 0.0, outputs=None) -> dict:
        """Six views at the agent's (or a given) position, view i at heading + 60°·i."""
        pose = np.asarray(self.pose if pose is None else pose, np.float64)
        self._check_pose(pose, "panorama pose")
        return self._sensor_noise(self.renderer.render_panorama(pose[0], pose[1], pose[2], pitch=pitch,
                                                                outputs=outputs or self.config.outputs))

    def _sensor_noise(self, views: dict) -> dict:
        """The agent's camera noise on rendered maps (single views or panorama stacks: fresh renders, so
        the noisy maps are written over them)."""
        n = self._noise
        if n is None or not n.sensors or self._streams is None:
            return views
        return sensor_noise(views, n, self._streams["source"], far=self.config.depth_range[1], overwrite=True)
