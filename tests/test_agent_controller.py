"""Controllers (geometric, oracle, learned), the occupancy map and the oracle's shortest paths."""

import math

import numpy as np
import pytest

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.controller import make_controller
from imaginenav_eval.agent.occupancy import FREE, OCCUPIED, OccupancyMap
from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors, floor_to_odom, odom_to_floor
from imaginenav_eval.agent.types import PRIV_ORACLE_CONTROLLER, odom_pose
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import generate_episodes
from imaginenav_eval.sim.house_generator import generate_house


@pytest.fixture(scope="module")
def world():
    house = generate_house(0)
    ep = generate_episodes(house, 1, seed=3, task="objectnav")[0]
    env = NavEnv(width=64, height=64)
    env.load_house(house)
    return house, ep, env


def _detour_case(house, seed=1):
    """A start and a navigable point 2 m away whose straight line is blocked (geodesic > 2.2 m)."""
    g = house.navgrid
    rng = np.random.default_rng(seed)
    for _ in range(2000):
        a = g.sample_navigable(rng, 1)[0]
        ang = rng.uniform(-math.pi, math.pi)
        b = a + 2.0 * np.array([math.cos(ang), math.sin(ang)])
        if not g.is_navigable(np.array([b[0]]), np.array([b[1]]))[0] or g.segment_free(*a, *b):
            continue
        geo = g.geodesic_distance(a, b)
        if 2.2 < geo < 3.5:
            return np.array([a[0], a[1], rng.uniform(-math.pi, math.pi)]), b, geo
    raise AssertionError("no detour case found")


def _drive(env, ctrl, obs, goal_odom, budget):
    ctrl.set_goal(goal_odom, budget=budget)
    n = 0
    while True:
        a = ctrl.act(obs, odom_pose(obs))
        if a is None:
            return obs, n
        obs, _, _, _ = env.step(a)
        n += 1


@pytest.mark.parametrize("kind", ["geometric", "oracle"])
def test_controller_reaches_a_waypoint_around_an_obstacle(world, kind):
    house, ep, env = world
    reached = 0
    for seed in (1, 2, 3):
        start, b, geo = _detour_case(house, seed)
        obs = env.reset(ep, start_pose=start)
        sensors = SimSensors(env)
        ctrl = make_controller(kind)
        ctrl.reset(intrinsics=sensors.intrinsics, privileged=SimPrivileged(env))
        ctrl.observe_panorama(sensors.panorama(), odom_pose(obs))
        goal = floor_to_odom(env.start_pose, [b[0], b[1], 0.0])[:2]
        obs, n = _drive(env, ctrl, obs, goal, budget=60)
        d = float(np.hypot(*(odom_pose(obs)[:2] - goal)))
        assert ctrl.status == "reached", (seed, ctrl.status, d, ctrl.records)
        assert d <= 0.3 and n >= geo / 0.25 - 1  # it went around: at least the geodesic's worth of steps
        reached += 1
        assert ctrl.records[-1]["status"] == "reached"
    assert reached == 3
    assert ctrl.privileged == ([PRIV_ORACLE_CONTROLLER] if kind == "oracle" else [])


def test_budget_ends_the_subgoal_and_is_recorded(world):
    house, ep, env = world
    start, b, _ = _detour_case(house, 1)
    obs = env.reset(ep, start_pose=start)
    ctrl = make_controller("geometric")
    ctrl.reset(intrinsics=SimSensors(env).intrinsics)
    goal = floor_to_odom(env.start_pose, [b[0], b[1], 0.0])[:2]
    obs, n = _drive(env, ctrl, obs, goal, budget=3)
    assert n == 3 and ctrl.status == "budget"
    assert ctrl.records == [{"goal": [round(float(v), 3) for v in goal], "status": "budget", "steps": 3,
                             "remaining_m": ctrl.records[0]["remaining_m"]}]
    assert ctrl.stats()["failures"] == 1


def test_oracle_snaps_a_point_behind_a_wall_to_the_agents_side():
    """grid-val episode 0's start: points ~1.1 m to the left lie behind a wall; plain nearest-cell
    snapping sent the oracle ~95 steps round the house. Now it stays on the agent's side."""
    house = generate_house(0)
    ep = generate_episodes(house, 1, seed=3, task="objectnav")[0]
    env = NavEnv(render=False)
    env.load_house(house)
    start = np.array([7.9324, 2.623, -2.49335116])  # grid-val episode 0's start pose
    worst = 0
    for deg in (40, 60, 80, 100):
        obs = env.reset(ep, start_pose=start)
        priv = SimPrivileged(env)
        p = odom_pose(obs)
        ang = math.radians(deg)
        goal = p[:2] + 1.1 * np.array([math.cos(ang), math.sin(ang)])
        fg = odom_to_floor(env.start_pose, [goal[0], goal[1], 0.0])
        assert not house.navgrid.is_navigable(np.array([fg[0]]), np.array([fg[1]]))[0]
        n = 0
        while n < 100:
            a = priv.shortest_path_action(goal)
            if a is None:
                break
            obs, _, _, _ = env.step(a)
            n += 1
        assert priv.status == "reached", (deg, priv.status, n)
        assert float(np.hypot(*(priv.target_odom - goal))) < 0.8
        worst = max(worst, n)
    assert worst <= 20


def test_oracle_reports_stuck_instead_of_spinning(world):
    house, ep, env = world
    obs = env.reset(ep)
    priv = SimPrivileged(env)
    priv.STUCK_ACTIONS = 3
    priv._best, priv._since_best = 0.0, 0  # pretend it was closer before: no progress from here on
    g = odom_pose(obs)[:2] + np.array([3.0, 0.0])
    priv.shortest_path_action(g)  # first call sets the goal (and resets the counter)
    priv._best = 0.0
    for _ in range(5):
        if priv.shortest_path_action(g) is None:
            break
    assert priv.status == "stuck"


def test_learned_controller_runs_a_fresh_policy(world):
    from imaginenav_train.pointnav import DEFAULT_MODEL, PointNavRunner, build_policy

    house, ep, env = world
    runner = PointNavRunner(build_policy(DEFAULT_MODEL), DEFAULT_MODEL)
    ctrl = make_controller("learned", pointnav=runner)
    obs = env.reset(ep)
    ctrl.reset(intrinsics=SimSensors(env).intrinsics)
    goal = odom_pose(obs)[:2] + np.array([0.0, 2.0])
    obs, n = _drive(env, ctrl, obs, goal, budget=6)
    assert ctrl.status in ("budget", "reached") and n <= 6
    assert runner.steps >= n  # every action came from the policy
    assert ctrl.records and ctrl.records[-1]["status"] == ctrl.status
    assert ctrl.privileged == []


def test_learned_controller_keeps_its_state_when_the_goal_is_only_re_aimed():
    """The approach re-sets the stand-off point at every detection (each step): a sub-goal moved by less
    than continue_within keeps the policy's recurrent state; a fresh goal, or one moved farther, resets it
    (before, every re-aim reset it and the policy turned in front of the target until the step limit)."""

    class Runner:
        def __init__(self):
            self.resets = 0

        def reset(self):
            self.resets += 1

        def act(self, depth, goal_rel):
            return 1

    r = Runner()
    ctrl = make_controller("learned", pointnav=r)
    ctrl.reset()
    assert r.resets == 1
    ctrl.set_goal((1.0, 2.0))
    assert r.resets == 2  # a fresh goal
    ctrl.set_goal((1.1, 2.2))  # re-aimed by 0.22 m while moving
    assert r.resets == 2 and ctrl.records[-1]["status"] == "replaced"
    ctrl.set_goal((3.0, 2.2))  # moved 1.9 m: another goal
    assert r.resets == 3
    ctrl.status = "reached"
    ctrl.set_goal((3.1, 2.2))  # near, but the last one had ended: a fresh goal
    assert r.resets == 4


def test_make_controller_errors():
    with pytest.raises(UserError, match="--pointnav"):
        make_controller("learned")
    with pytest.raises(UserError, match="choose one of"):
        make_controller("teleport")
    with pytest.raises(ValueError, match="privileged"):
        make_controller("oracle").reset()


def test_occupancy_map_from_a_panorama_matches_the_house(world):
    from scipy import ndimage

    house, ep, env = world
    env_full = NavEnv(width=128, height=128)
    env_full.load_house(house)
    obs = env_full.reset(ep)
    m = OccupancyMap(SimSensors(env_full).intrinsics)
    m.integrate_panorama(env_full.panorama(outputs=("depth",))["depth"], odom_pose(obs))
    g = house.navgrid
    near_obstacle = ndimage.distance_transform_edt(~g.obstacles) * g.resolution
    for state, check in ((OCCUPIED, lambda d: (d <= 0.1).mean() > 0.98), (FREE, lambda d: (d > 0.0).mean() > 0.97)):
        r, c = np.nonzero(m.grid == state)
        assert len(r) > 100
        x, y = m.cell_center(r, c)
        fl = np.array([odom_to_floor(env_full.start_pose, [a, b, 0.0])[:2] for a, b in zip(x, y)])
        gr, gc = g.to_cell(fl[:, 0], fl[:, 1])
        ok = g.in_bounds(gr, gc)
        assert check(near_obstacle[gr[ok], gc[ok]]), state
    env_full.close()
