"""The controller: drives the agent to a waypoint in the odometry frame, one discrete action a step.

    ctrl = make_controller("geometric")          # or "learned" (pointnav=CKPT or a runner), "oracle"
    ctrl.reset(intrinsics=sensors.intrinsics, privileged=privileged)
    ctrl.set_goal(option.pose, budget=11)        # a pose (x, y, yaw) or a point (x, y)
    a = ctrl.act(obs, odom_pose(obs))            # an action, or None: this sub-goal is over

``act`` returns None when the sub-goal is over, and ``status`` says why: ``reached`` (within
``reach_distance``), ``budget`` (its step budget ran out: the paper's T-step rule ends the cycle),
``unreachable`` or ``stuck`` (no way found / no progress; recorded as a controller failure). Every
sub-goal ends in one record of ``records`` (goal, status, steps, remaining distance).

Kinds
-----
* ``geometric``: an occupancy grid from depth + pose (:mod:`imaginenav_eval.agent.occupancy`)
  and a local planner: fast marching from the goal over the obstacle-inflated grid (unknown space
  optimistically passable), then the discrete action that follows the field (among the 12
  headings reachable by 30° turns, the one whose 0.25 m step lowers the distance most; forward
  when that is the current heading). A forward move that does not move marks a bump in the map.
  No checkpoint, no privileged information.
* ``learned``: the trained PointNav policy (``imaginenav_train.pointnav.PointNavRunner``): depth +
  the goal relative to the agent (dx right, dy forward) from GPS+compass; its STOP ends the
  sub-goal. The policy's recurrent state is reset for every new sub-goal.
* ``oracle``: the simulator's shortest path to the waypoint (privileged: PRIV_ORACLE_CONTROLLER);
  it isolates the planner's quality in ablations.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.agent.types import PRIV_ORACLE_CONTROLLER, Intrinsics, Variant, choose_variant

ENDED = ("reached", "budget", "unreachable", "stuck")


class Controller:
    """Shared bookkeeping: the goal, its step budget, the status and the per-sub-goal records."""

    name = "controller"
    privileged: list[str] = []

    def __init__(self, reach_distance: float = 0.25, default_budget: int = 200):
        self.reach_distance = float(reach_distance)
        self.default_budget = int(default_budget)
        self.records: list[dict] = []
        self.goal: np.ndarray | None = None
        self.status = "idle"
        self.steps = 0
        self.budget = self.default_budget
        self.intrinsics = Intrinsics()
        self.privileged_access = None

    # ------------------------------------------------------------------ episode / goal
    def reset(self, intrinsics: Intrinsics | None = None, privileged=None) -> None:
        self.records = []
        self.goal = None
        self.status = "idle"
        self.steps = 0
        if intrinsics is not None:
            self.intrinsics = intrinsics
        self.privileged_access = privileged

    def set_goal(self, goal, budget: int | None = None) -> None:
        """A new sub-goal: a pose (x, y, yaw) or a point (x, y), odometry frame. An unfinished one
        is recorded as ``replaced``."""
        g = np.asarray(goal, np.float64).ravel()
        if g.size < 2 or not np.isfinite(g[:2]).all():
            raise ValueError(f"controller goal must be a finite (x, y[, yaw]), got {g.tolist()}")
        shift = None  # how far an unfinished sub-goal moved (the approach re-aims at each new detection)
        if self.goal is not None and self.status == "moving":
            self._record("replaced", None)
            shift = float(np.hypot(*(g[:2] - self.goal)))
        self.goal = g[:2].copy()
        self.budget = self.default_budget if budget is None else max(1, int(budget))
        self.steps = 0
        self.status = "moving"
        self._on_goal(shift)

    def _on_goal(self, shift: float | None) -> None:
        """A new sub-goal was set; ``shift``: how far it moved an unfinished one (None: a fresh goal)."""

    def _record(self, status: str, agent_pose) -> None:
        rem = None if agent_pose is None else float(np.hypot(*(np.asarray(agent_pose)[:2] - self.goal)))
        self.records.append({"goal": [round(float(v), 3) for v in self.goal], "status": status,
                             "steps": self.steps, "remaining_m": None if rem is None else round(rem, 3)})

    def _end(self, status: str, agent_pose):
        self.status = status
        self._record(status, agent_pose)
        return None

    # ------------------------------------------------------------------ stepping
    def observe(self, obs: dict, agent_pose) -> None:
        """Take in an observation without acting (the map of the geometric controller)."""

    def observe_panorama(self, pano: dict, agent_pose) -> None:
        """Take in a 6-view panorama (free sensor; the geometric controller maps it)."""

    def act(self, obs: dict, agent_pose) -> int | None:
        pose = np.asarray(agent_pose, np.float64)
        self.observe(obs, pose)
        if self.goal is None or self.status != "moving":
            return None
        if float(np.hypot(*(pose[:2] - self.goal))) <= self.reach_distance:
            return self._end("reached", pose)
        if self.steps >= self.budget:
            return self._end("budget", pose)
        a = self._act(obs, pose)
        if a is None:
            return None if self.status != "moving" else self._end("reached", pose)
        self.steps += 1
        return int(a)

    def _act(self, obs: dict, pose: np.ndarray) -> int | None:
        raise NotImplementedError

    def stats(self) -> dict:
        counts = {s: 0 for s in ENDED + ("replaced",)}
        for r in self.records:
            counts[r["status"]] = counts.get(r["status"], 0) + 1
        return {"controller": self.name, "subgoals": len(self.records),
                **{f"subgoals_{k}": v for k, v in counts.items()},
                "failures": counts["unreachable"] + counts["stuck"] + counts["budget"]}


# ---------------------------------------------------------------------------------------- geometric
class GeometricController(Controller):
    name = "geometric"
    privileged: list[str] = []

    def __init__(self, reach_distance: float = 0.25, default_budget: int = 200, radius: float = 0.2,
                 resolution: float = 0.05, plan_pad: float = 2.0, stuck_turns: int = 12,
                 forward_step: float = 0.25, turn_deg: float = 30.0):
        super().__init__(reach_distance, default_budget)
        self.radius = float(radius)  # agent radius 0.18 m + a little margin
        self.resolution = float(resolution)
        self.plan_pad = float(plan_pad)
        self.stuck_turns = int(stuck_turns)
        self.step_m = float(forward_step)
        self.turn = math.radians(turn_deg)
        self.n_headings = int(round(2 * math.pi / self.turn))
        self.map = None
        self._last = None  # (pose, action) of the previous step, for bump detection
        self.replans = 0
        self._plan = None

    def reset(self, intrinsics: Intrinsics | None = None, privileged=None) -> None:
        from imaginenav_eval.agent.occupancy import OccupancyMap

        super().reset(intrinsics, privileged)
        self.map = OccupancyMap(self.intrinsics, resolution=self.resolution)
        self._last = None
        self.replans = 0
        self._on_goal(None)

    def _on_goal(self, shift: float | None) -> None:
        self._no_progress = 0
        self._best = math.inf
        self._faced: set[int] = set()
        self._last_turn = None
        self._plan = None

    def observe(self, obs: dict, agent_pose) -> None:
        if self.map is None:
            self.reset()
        pose = np.asarray(agent_pose, np.float64)
        if self._last is not None:
            lp, la = self._last
            if la == MOVE_FORWARD and float(np.hypot(*(pose[:2] - lp[:2]))) < 0.03:
                self.map.mark_blocked(lp)
            self._last = None
        if "depth" in obs:
            self.map.integrate(obs["depth"], pose, float(obs.get("pitch", 0.0)))

    def observe_panorama(self, pano: dict, agent_pose) -> None:
        if self.map is None:
            self.reset()
        self.map.integrate_panorama(pano["depth"], agent_pose)

    def stats(self) -> dict:
        return {**super().stats(), "replans": self.replans}

    def _act(self, obs: dict, pose: np.ndarray) -> int | None:
        a = self.next_action(pose, self.goal)
        if a is None:
            return None
        self._last = (pose.copy(), a)
        return a

    def next_action(self, pose: np.ndarray, goal) -> int | None:
        """The action that follows the map's shortest path from ``pose`` to ``goal`` (None: ended,
        with ``status`` set)."""
        from imaginenav_eval.agent.occupancy import plan_field

        m = self.map
        field = None
        if self._plan is not None:  # reuse the last field while no new obstacle entered its window
            f, win, g, n_occ = self._plan
            r, c = m.to_cell(pose[0], pose[1])
            margin = int(round(0.75 / m.resolution))
            inside = win[0] + margin <= r < win[1] - margin and win[2] + margin <= c < win[3] - margin
            if inside and np.array_equal(g, goal) and self._occupied(win) == n_occ:
                field = f
                if not math.isfinite(self._lookup(field, win, pose[0], pose[1])):
                    field = None
        if field is None:
            field, win, goal_cell = plan_field(m, goal, pose[:2], radius=self.radius, pad_m=self.plan_pad)
            if field is None:
                self._plan = None
                return self._end("unreachable", pose)
            self._plan = (field, win, np.array(goal, np.float64), self._occupied(win))
            self.replans += 1
        here = self._lookup(field, win, pose[0], pose[1])
        if not math.isfinite(here):
            return self._end("unreachable", pose)
        if here <= self.reach_distance:  # at the passable cell nearest a goal inside an obstacle
            return self._end("reached", pose)
        if here < self._best - 1e-3:
            self._best, self._no_progress = here, 0
        else:
            self._no_progress += 1
            if self._no_progress > self.stuck_turns + 4:
                return self._end("stuck", pose)
        x, y, yaw = (float(v) for v in pose)
        k = np.arange(self.n_headings)
        h = yaw + k * self.turn
        # each heading's step, sampled every half cell: all samples must be passable
        t = np.linspace(0.0, 1.0, int(math.ceil(self.step_m / (self.resolution / 2))) + 1)[1:]
        sx = x + np.outer(np.cos(h), t) * self.step_m
        sy = y + np.outer(np.sin(h), t) * self.step_m
        vals = self._lookup(field, win, sx, sy)
        ok = np.isfinite(vals).all(axis=1)
        end = np.where(ok, vals[:, -1], np.inf)
        best = float(np.min(end))
        turns = np.minimum(k, self.n_headings - k)
        if not math.isfinite(best) or best >= here - 1e-3:
            # no straight step helps: at the goal within a step, or blocked — look around
            if float(np.hypot(x - goal[0], y - goal[1])) <= self.reach_distance + self.step_m or \
                    here <= self.reach_distance + self.step_m:
                return self._end("reached", pose)
            self._last_turn = TURN_LEFT
            return TURN_LEFT
        score = end + turns * 1e-4 + (end > best + 0.02) * 1e3
        kk = int(np.argmin(score))
        a = MOVE_FORWARD if kk == 0 else (TURN_LEFT if kk <= self.n_headings // 2 else TURN_RIGHT)
        # no turning back and forth: a map update or a step end near a cell boundary can make two
        # headings each prefer the other. A turn towards a heading already faced since the last
        # forward move becomes the forward move when that helps, else the turn goes on the same way
        here_k = int(round(yaw / self.turn)) % self.n_headings
        if a == MOVE_FORWARD:
            self._faced = set()
        else:
            self._faced.add(here_k)
            nxt = (here_k + (1 if a == TURN_LEFT else -1)) % self.n_headings
            if nxt in self._faced:
                if end[0] < here - 1e-3:
                    a = MOVE_FORWARD
                    self._faced = set()
                else:
                    a = self._last_turn or TURN_LEFT
        self._last_turn = a if a != MOVE_FORWARD else None
        return a

    def _occupied(self, win) -> int:
        from imaginenav_eval.agent.occupancy import OCCUPIED

        r0, r1, c0, c1 = win
        return int(np.count_nonzero(self.map.grid[r0:r1, c0:c1] == OCCUPIED))

    def _lookup(self, field, win, x, y):
        r0, r1, c0, c1 = win
        r, c = self.map.to_cell(x, y)
        r, c = np.asarray(r) - r0, np.asarray(c) - c0
        ok = (r >= 0) & (r < r1 - r0) & (c >= 0) & (c < c1 - c0)
        if np.ndim(r) == 0:
            return float(field[r, c]) if ok else math.inf
        out = np.full(np.shape(r), np.inf)
        out[ok] = field[r[ok], c[ok]]
        return out


# ---------------------------------------------------------------------------------------- learned
class LearnedController(Controller):
    name = "learned"
    privileged: list[str] = []

    CONTINUE_WITHIN = 0.5  # metres

    def __init__(self, runner, reach_distance: float = 0.25, default_budget: int = 200,
                 continue_within: float = CONTINUE_WITHIN):
        super().__init__(reach_distance, default_budget)
        self.runner = runner
        self.continue_within = float(continue_within)
        self.policy_stops = 0

    def reset(self, intrinsics: Intrinsics | None = None, privileged=None) -> None:
        super().reset(intrinsics, privileged)
        self.runner.reset()
        self.policy_stops = 0

    def _on_goal(self, shift: float | None) -> None:
        # the policy was trained from a fresh recurrent state per goal, and its goal input moves with every
        # step it takes; a sub-goal re-aimed by less than CONTINUE_WITHIN (the approach re-sets the stand-off
        # point at every detection, each step) is the same goal a little moved, so the policy goes on with its
        # state: resetting it at every step left it turning in front of the target (issue #17: 17 of the 24
        # ObjectNav episodes grid-val lost to the geometric controller, ~450 resets each, never a STOP)
        if shift is None or shift > self.continue_within:
            self.runner.reset()

    def _act(self, obs: dict, pose: np.ndarray) -> int | None:
        from imaginenav_data.poses import relative_pose

        rel = relative_pose(pose, np.array([self.goal[0], self.goal[1], pose[2]]))[:2]
        a = int(self.runner.act(np.asarray(obs["depth"], np.float32), rel.astype(np.float32)))
        if a == STOP:  # the policy believes it has arrived
            self.policy_stops += 1
            return self._end("reached", pose)
        return a

    def stats(self) -> dict:
        return {**super().stats(), "policy_stops": self.policy_stops}


# ---------------------------------------------------------------------------------------- oracle
class OracleController(Controller):
    name = "oracle"
    privileged = [PRIV_ORACLE_CONTROLLER]

    def reset(self, intrinsics: Intrinsics | None = None, privileged=None) -> None:
        if privileged is None:
            raise ValueError("the oracle controller needs the simulator's privileged access (shortest paths)")
        super().reset(intrinsics, privileged)

    def _act(self, obs: dict, pose: np.ndarray) -> int | None:
        p = self.privileged_access
        a = p.shortest_path_action(self.goal, stop_distance=self.reach_distance)
        if a is None:
            status = getattr(p, "status", "reached")
            return self._end(status if status in ENDED else "reached", pose)
        return a


# ---------------------------------------------------------------------------------------- factory
def _learned(pointnav=None, **opts) -> LearnedController:
    if pointnav is None:
        from imaginenav_data.errors import UserError

        raise UserError("--controller learned: needs a PointNav checkpoint (--pointnav CKPT)")
    runner = pointnav
    if not hasattr(runner, "act"):
        from imaginenav_train.pointnav import PointNavRunner

        runner = PointNavRunner.from_checkpoint(pointnav)
    return LearnedController(runner, **opts)


# the family's table (see :class:`imaginenav_eval.agent.types.Variant`)
CONTROLLERS = {
    "learned": Variant(_learned, "the trained PointNav policy (--pointnav)", needs=("pointnav",)),
    "geometric": Variant(GeometricController, "occupancy grid from depth + odometry and a fast-marching planner"),
    "oracle": Variant(OracleController, "simulator shortest paths", privileged=(PRIV_ORACLE_CONTROLLER,)),
}


def make_controller(kind: str, pointnav=None, **opts) -> Controller:
    """``learned`` (``pointnav`` = a checkpoint path or a runner with ``reset()`` / ``act(depth,
    goal_rel)``), ``geometric`` or ``oracle`` (:data:`CONTROLLERS`). ``opts`` go to the controller
    (reach_distance, ...)."""
    v = choose_variant(CONTROLLERS, kind, "--controller")
    return v.factory(**opts, **({"pointnav": pointnav} if "pointnav" in v.needs else {}))
