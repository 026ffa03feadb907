"""The runner's side of the agent loop: a simulator env seen through the agent's sensors, and the
privileged accessors (true views at any pose, shortest paths) that oracle components may use.

The agent works in the odometry frame (:mod:`imaginenav_eval.agent.types`); this module is the only
place that converts between it and the simulator's floor frame.

What an agent may see follows from what its components declare (:func:`episode_inputs`): the
runner grants the union of their privileges (:data:`~imaginenav_eval.agent.types.PRIV_ACCESS`) and
strips the rest — the true pose always; the semantic and instance maps of observations, panoramas
and rendered views unless a privilege opens them; the goal's instance id and (InsINav) its category
text likewise. Without a privilege that opens the simulator, the agent's privileged handle is a
:class:`NoPrivilegedAccess`, which raises :class:`PrivilegeError` on any use.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.poses import compose_pose, relative_pose
from imaginenav_eval.agent.types import Goal, Intrinsics, access_of, privileged_for

ALL_MAPS = ("rgb", "depth", "semantic", "instance")
# observation keys every agent gets: its camera, its GPS+compass (odometry frame), its camera pitch,
# and the goal (``objectgoal`` is dropped on InsINav episodes without the goal-category privilege)
OBS_KEYS = ("rgb", "depth", "gps", "compass", "pitch", "objectgoal", "instance_imagegoal")

# the odometry frame's origin pose expressed in itself: at the start, facing +y
ODOM_START = np.array([0.0, 0.0, math.pi / 2])


def odom_to_floor(start_pose, pose_odom) -> np.ndarray:
    """Odometry-frame pose (x, y, yaw) → floor frame, given the episode's floor-frame start pose."""
    rel = relative_pose(ODOM_START, np.asarray(pose_odom, np.float64))
    return compose_pose(np.asarray(start_pose, np.float64), rel)


def floor_to_odom(start_pose, pose_floor) -> np.ndarray:
    """Floor-frame pose → odometry frame (the inverse of :func:`odom_to_floor`)."""
    rel = relative_pose(np.asarray(start_pose, np.float64), np.asarray(pose_floor, np.float64))
    return compose_pose(ODOM_START, rel)


class PrivilegeError(RuntimeError):
    """A component reached for simulator state that its configuration did not declare."""


class NoPrivilegedAccess:
    """The privileged handle of a configuration that declares no simulator access: any use raises."""

    def __init__(self, who: str = "this configuration"):
        object.__setattr__(self, "_who", who)

    def __getattr__(self, name):
        raise PrivilegeError(f"{self._who} declares no privileged simulator access, yet a component asked for "
                             f"'{name}' (declare the privilege in its ``privileged`` list)")

    def __setattr__(self, name, value):
        raise PrivilegeError(f"{self._who} declares no privileged simulator access")


def _only(views: dict, keys) -> dict:
    return {k: v for k, v in views.items() if k in keys}


def _intrinsics(env) -> Intrinsics:
    c = env.config
    return Intrinsics(width=c.width, height=c.height, hfov_deg=c.hfov_deg, camera_height=c.camera_height,
                      depth_range=tuple(c.depth_range))


class SimSensors:
    """The agent's 6-camera rig over a :class:`~imaginenav_eval.sim.env.NavEnv` (no steps spent).

    ``outputs``: the maps each panorama carries. The runner names them from the agent's privileges
    (:func:`episode_inputs`); every map (the default) is for tests that wire components by hand. The
    env is not an attribute: components see the rig, not the simulator."""

    def __init__(self, env, outputs=ALL_MAPS):
        self.intrinsics = _intrinsics(env)
        self.outputs = tuple(outputs)
        outs = self.outputs
        # the renderer returns the instance and semantic maps together: keep only what was asked for
        self._render = lambda: _only(env.panorama(outputs=outs), outs)

    def panorama(self) -> dict:
        return self._render()


class SimPrivileged:
    """Privileged access for oracle components; every caller names its use in ``privileged``.
    ``outputs``: the maps :meth:`render_odom` returns (the label maps only when a privilege opens them)."""

    # how strongly the snapped target prefers cells the agent reaches sooner (per metre of path)
    SNAP_PATH_WEIGHT = 0.25
    # the oracle gives up (status "stuck") after this many actions without getting closer
    STUCK_ACTIONS = 16

    def __init__(self, env, outputs=ALL_MAPS):
        self._env = env
        self.outputs = tuple(outputs)
        self._goal_follower = None
        self._follower = None
        self._follower_key = None
        self.status = "idle"  # idle | moving | reached | unreachable | stuck
        self.target_odom: np.ndarray | None = None  # where the oracle is really driving (snapped)
        self._best = math.inf
        self._since_best = 0

    def to_floor(self, pose_odom) -> np.ndarray:
        """An odometry-frame pose on the floor. Under noisy odometry (:mod:`imaginenav_eval.sim.noise`)
        a pose the agent believes is at ``p`` maps through its TRUE pose and its believed one
        (floor = true ∘ believed⁻¹ ∘ p), so "2 m ahead of me" is 2 m ahead of where the agent really is."""
        env = self._env
        fp = odom_to_floor(env.start_pose, pose_odom)
        if getattr(env, "true_odometry", True):
            return fp
        return compose_pose(env.pose, relative_pose(env.odometry_pose, fp))

    def to_odom(self, pose_floor) -> np.ndarray:
        """The inverse of :meth:`to_floor`."""
        env = self._env
        if not getattr(env, "true_odometry", True):
            pose_floor = compose_pose(env.odometry_pose, relative_pose(env.pose, np.asarray(pose_floor, np.float64)))
        return floor_to_odom(env.start_pose, pose_floor)

    def render_odom(self, pose) -> dict:
        p = np.asarray(pose, np.float64)
        if p.shape == (2,):
            p = np.array([p[0], p[1], math.pi / 2])
        fp = self.to_floor(p)
        x0, y0, x1, y1 = self._env.house.bounds  # imagined poses may lie outside the house
        fp[0] = min(max(fp[0], x0), x1)
        fp[1] = min(max(fp[1], y0), y1)
        return _only(self._env.render_at(fp, 0.0, outputs=self.outputs), self.outputs)

    def goal_action(self, stop_distance: float = 0.05) -> int:
        """The next action along the simulator's shortest path to the episode's goal (the oracle agent)."""
        from imaginenav_eval.sim.shortest_path import ShortestPathFollower

        env = self._env
        key = (id(env.house), id(env.goal_field))
        if self._goal_follower is None or self._goal_follower[0] != key:
            self._goal_follower = (key, ShortestPathFollower(env.house.navgrid, env.goal_field,
                                                             stop_distance=stop_distance))
        return int(self._goal_follower[1].next_action(env.pose))

    def snap_target(self, goal_floor_xy) -> tuple[int, int] | None:
        """The navigable cell the oracle drives to for a floor-frame point (None: none reachable).

        A navigable point is kept as it is. A point inside furniture or a wall (or behind one) goes
        to the reachable cell minimising ``distance to the point + SNAP_PATH_WEIGHT * path length
        from the agent``: plain nearest-cell snapping can pick the far side of a wall, which is
        10 m of corridors away although a cell on the agent's side is 0.3 m from the point.
        """
        grid = self._env.house.navgrid
        gx, gy = float(goal_floor_xy[0]), float(goal_floor_xy[1])
        ax, ay = float(self._env.pose[0]), float(self._env.pose[1])
        r, c = grid.to_cell(ax, ay)
        if not (grid.in_bounds(r, c) and grid.navigable[r, c]):
            r, c = grid.nearest_navigable(int(r), int(c), max_radius=6)
            if r is None:
                return None
        from_agent = grid._point_field(int(r), int(c))  # cached per cell
        gr, gc = grid.to_cell(gx, gy)
        if grid.in_bounds(gr, gc) and np.isfinite(from_agent[gr, gc]):
            return int(gr), int(gc)
        h, w = grid.shape
        xs = grid.origin[0] + (np.arange(w) + 0.5) * grid.resolution
        ys = grid.origin[1] + (np.arange(h) + 0.5) * grid.resolution
        cost = np.hypot(xs[None, :] - gx, ys[:, None] - gy) + self.SNAP_PATH_WEIGHT * from_agent
        k = int(np.argmin(cost))
        if not np.isfinite(cost.flat[k]):
            return None
        return divmod(k, w)

    def shortest_path_action(self, goal_xy, stop_distance: float = 0.25) -> int | None:
        """Next oracle action towards an odometry-frame point; None once within ``stop_distance``
        (geodesic) of it, when it is unreachable, or when the follower stops making progress.
        ``status`` says which (reached / unreachable / stuck) and ``target_odom`` where it drove.

        Points off the navigable set are snapped with :meth:`snap_target`.
        """
        from imaginenav_eval.sim.shortest_path import ShortestPathFollower

        g = np.asarray(goal_xy, np.float64)[:2]
        fg = self.to_floor(np.array([g[0], g[1], 0.0]))[:2]
        grid = self._env.house.navgrid
        key = (id(self._env.house), tuple(np.round(self._env.start_pose, 4)), round(float(g[0]), 3),
               round(float(g[1]), 3), float(stop_distance))
        if self._follower_key != key:
            self._follower_key = key
            self._best, self._since_best = math.inf, 0
            cell = self.snap_target(fg)
            if cell is None:
                self._follower, self.target_odom, self.status = None, None, "unreachable"
                return None
            tx, ty = grid.cell_center(*cell)
            self.target_odom = self.to_odom(np.array([float(tx), float(ty), 0.0]))[:2]
            self._follower = ShortestPathFollower(grid, grid._point_field(*cell), stop_distance=stop_distance)
            self.status = "moving"
        if self._follower is None or self.status in ("unreachable", "stuck"):
            return None
        here = grid.lookup(self._follower.field, self._env.pose[0], self._env.pose[1])
        if not np.isfinite(here):
            self.status = "unreachable"
            return None
        if here < self._best - 1e-3:
            self._best, self._since_best = here, 0
        else:
            self._since_best += 1
            if self._since_best > self.STUCK_ACTIONS:
                self.status = "stuck"
                return None
        a = self._follower.next_action(self._env.pose)
        if a == 0:  # STOP from the follower means: reached
            self.status = "reached"
            return None
        return a


# ---------------------------------------------------------------------------------- what an agent sees
class EpisodeInputs:
    """What one episode gives an agent, cut to its privileges: the goal, the sensor rig, the privileged
    handle, and :meth:`observe` to strip each observation."""

    def __init__(self, env, ep, privileged: list[str], obs: dict):
        from imaginenav_eval.sim.objects import CATEGORY_INDEX

        access = access_of(privileged)
        self.privileged = sorted(set(privileged))
        self.access = access
        maps = ("rgb", "depth") + tuple(m for m in ("semantic", "instance") if m in access)
        self.maps = maps
        with_category = ep.task != "insinav" or "goal-category" in access
        self.keys = frozenset(k for k in OBS_KEYS if with_category or k != "objectgoal") | frozenset(maps)
        cat = ep.object_category if with_category else None
        iid = getattr(ep, "goal_object_id", None)
        self.goal = Goal(task=ep.task, category=cat, category_index=None if cat is None else CATEGORY_INDEX[cat],
                         image=obs.get("instance_imagegoal"),
                         instance_id=int(iid) if iid is not None and "goal-instance-id" in access else None)
        self.sensors = SimSensors(env, outputs=maps)
        self.handle = SimPrivileged(env, outputs=maps) if "simulator" in access else NoPrivilegedAccess(
            "this agent configuration")

    def observe(self, obs: dict) -> dict:
        """The observation without what the agent's privileges do not open (the true pose always)."""
        return {k: v for k, v in obs.items() if k in self.keys}


def episode_inputs(env, agent, ep, obs: dict) -> EpisodeInputs:
    """The goal, rig and handle for ``agent`` on ``ep`` (after ``env.reset(ep)`` gave ``obs``): exactly
    what its declared privileges open."""
    return EpisodeInputs(env, ep, privileged_for(agent, ep.task), obs)
