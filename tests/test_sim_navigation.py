import math

import numpy as np
import pytest

from imaginenav_data.schema import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.sim.env import NavEnv
from imaginenav_eval.sim.episodes import NavEpisode, generate_episodes
from imaginenav_eval.sim.house import wall_pieces
from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_eval.sim.shortest_path import ShortestPathFollower


@pytest.fixture(scope="module")
def house():
    return generate_house(4)


def _wall_facing_pose(house):
    """A navigable point 0.5 m in front of a long solid exterior wall, and the wall's coordinate."""
    g = house.navgrid
    x0, y0, x1, y1 = house.bounds
    for x in np.arange(x0 + 0.5, x1 - 0.5, 0.05):
        y = y0 + 0.05 + 0.5
        if g.is_navigable(x, y) and g.is_navigable(x - 0.4, y) and g.is_navigable(x + 0.4, y):
            return x, y, y0 + 0.05
    raise AssertionError("no free spot along the south wall")


def _episode(house, start, task="pointnav", goal=(0, 0)):
    return NavEpisode("t", house.scene_id, task, start, None, [], 10.0, 10.0, goal_position=goal)


def test_walking_into_a_wall_stops_and_counts_collisions(house):
    env = NavEnv(render=False)
    x, y, wall_y = _wall_facing_pose(house)
    env.reset(_episode(house, (x, y, -math.pi / 2), goal=(x, y + 1.0)))
    for _ in range(8):
        _, _, _, info = env.step(MOVE_FORWARD)
    px, py, _ = env.pose
    # never inside the wall or beyond it: the agent's body stays clear by its radius
    assert py - 0.18 >= wall_y - 1e-6
    assert env.collisions >= 5
    assert abs(px - x) < 1e-6  # head-on: no sideways slide
    assert house.navgrid.is_navigable(px, py)


def test_sliding_along_a_wall(house):
    env = NavEnv(render=False)
    x, y, wall_y = _wall_facing_pose(house)
    # heading 30 degrees off the wall direction, into the wall
    env.reset(_episode(house, (x - 0.3, y, -math.pi / 2 + math.radians(60)), goal=(x, y + 1.0)))
    xs = []
    for _ in range(6):
        _, _, _, info = env.step(MOVE_FORWARD)
        xs.append(env.pose[0])
    assert env.collisions >= 1
    assert xs[-1] > xs[0] + 0.3  # kept moving along the wall
    assert env.pose[1] - 0.18 >= wall_y - 1e-6


def test_no_move_crosses_a_wall_random_walk(house):
    env = NavEnv(render=False)
    rng = np.random.default_rng(0)
    g = house.navgrid
    x, y = g.sample_navigable(rng, 1)[0]
    env.reset(_episode(house, (x, y, 0.0), goal=(x, y)))
    pieces = [p for p in wall_pieces(house) if p[2] <= 1e-6]
    env.config.max_steps = 10_000
    for _ in range(1500):
        prev = env.pose.copy()
        a = int(rng.choice([MOVE_FORWARD, MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]))
        env.step(a)
        assert g.is_navigable(env.pose[0], env.pose[1])
        # the segment travelled never passes through a solid wall box
        t = np.linspace(0, 1, 20)
        px = prev[0] + t * (env.pose[0] - prev[0])
        py = prev[1] + t * (env.pose[1] - prev[1])
        for x0, y0, _, x1, y1, _, _ in pieces:
            assert not np.any((px > x0) & (px < x1) & (py > y0) & (py < y1))


def test_turns_and_tilt(house):
    env = NavEnv(render=False)
    rng = np.random.default_rng(1)
    x, y = house.navgrid.sample_navigable(rng, 1)[0]
    env.reset(_episode(house, (x, y, 0.0), goal=(x, y)))
    env.step(TURN_LEFT)
    assert env.pose[2] == pytest.approx(math.radians(30))
    env.step(TURN_RIGHT)
    env.step(TURN_RIGHT)
    assert env.pose[2] == pytest.approx(math.radians(-30))
    for _ in range(3):
        env.step(LOOK_UP)
    assert env.pitch == pytest.approx(math.radians(60))  # clamped
    env.step(LOOK_DOWN)
    assert env.pitch == pytest.approx(math.radians(30))
    obs = env.observe()
    assert obs["compass"] == pytest.approx(math.radians(-30), abs=1e-6)
    assert np.allclose(obs["gps"], 0.0)


def test_gps_compass_are_relative_to_start(house):
    env = NavEnv(render=False)
    x, y, _ = _wall_facing_pose(house)
    env.reset(_episode(house, (x, y, math.pi / 2), goal=(x, y)))  # facing +y, away from the wall
    env.step(MOVE_FORWARD)
    env.step(MOVE_FORWARD)
    obs = env.observe()
    assert obs["gps"][1] == pytest.approx(0.5, abs=1e-6)  # forward
    assert obs["gps"][0] == pytest.approx(0.0, abs=1e-6)  # lateral


def test_geodesic_at_least_euclidean(house):
    g = house.navgrid
    rng = np.random.default_rng(2)
    pts = g.sample_navigable(rng, 30)
    for a, b in zip(pts[:15], pts[15:]):
        geo = g.geodesic_distance(a, b)
        euc = float(np.hypot(*(a - b)))
        assert math.isfinite(geo)
        assert geo >= euc - g.resolution, (geo, euc)
        # and FMM is accurate on open ground: not more than 8% + a cell above the straight line
        if g.segment_free(a[0], a[1], b[0], b[1]):
            assert geo <= euc * 1.04 + 2 * g.resolution, (geo, euc)


def test_distance_on_an_open_line_is_metric(house):
    g = house.navgrid
    x, y, _ = _wall_facing_pose(house)
    d = g.geodesic_distance((x, y), (x, y + 1.0)) if g.segment_free(x, y, x, y + 1.0) else None
    if d is not None:
        assert d == pytest.approx(1.0, abs=0.06)


def test_shortest_path_actions_reach_goals_and_every_episode_is_solvable():
    env = NavEnv(render=False)
    n = 0
    for seed in (0, 3, 9):
        h = generate_house(seed)
        for task in ("objectnav", "insinav", "pointnav"):
            for ep in generate_episodes(h, 4, seed=1, task=task):
                env.reset(ep)
                assert ep.geodesic_distance >= 1.0 and math.isfinite(ep.geodesic_distance)
                assert env.distance_to_goal() == pytest.approx(ep.geodesic_distance)
                f = ShortestPathFollower(h.navgrid, env.goal_field,
                                         stop_distance=0.0 if task != "pointnav" else 0.15)
                done = False
                while not done:
                    _, _, done, info = env.step(f.next_action(env.pose))
                m = info["metrics"]
                assert m["success"] == 1.0, (ep.episode_id, m)
                assert m["spl"] > 0.75
                n += 1
    assert n >= 25


def test_episode_constraints_hold():
    h = generate_house(5)
    eps = generate_episodes(h, 10, seed=3, task="objectnav")
    assert len(eps) == 10
    ratios = [e.geodesic_distance / e.euclidean_distance for e in eps]
    assert np.mean(np.asarray(ratios) >= 1.1) >= 0.6
    other_room = [h.room_at(*e.start_pose[:2]) not in {h.object(i).room for i in e.goal_object_ids} for e in eps]
    assert np.mean(other_room) >= 0.5
    assert generate_episodes(h, 10, seed=3, task="objectnav")[3].start_pose == eps[3].start_pose


def test_insinav_episodes_have_distractor_instances():
    found = 0
    for seed in range(6):
        h = generate_house(seed)
        for ep in generate_episodes(h, 3, seed=0, task="insinav"):
            assert ep.goal_object_id in ep.goal_object_ids
            assert len(ep.goal_object_ids) >= 2
            assert h.object(ep.goal_object_id).category == ep.object_category
            gx, gy, _ = ep.goal_image_pose
            assert h.navgrid.is_navigable(gx, gy)
            found += 1
    assert found >= 5


def test_view_points_within_radius_and_visible(house):
    obj = house.objects_of("bed")[0] if house.objects_of("bed") else house.objects[0]
    m = house.navgrid.view_point_mask(obj.bbox)
    rr, cc = np.nonzero(m)
    x, y = house.navgrid.cell_center(rr, cc)
    x0, y0, x1, y1, _ = obj.bbox
    d = np.hypot(x - np.clip(x, x0, x1), y - np.clip(y, y0, y1))
    assert len(d) > 10 and d.max() <= 1.0 + 1e-9
    # all view points are in the object's room or seen through a doorway, never through a wall:
    assert house.navgrid.navigable[m].all()


def test_stop_immediately_fails_unless_at_goal(house):
    env = NavEnv(render=False)
    eps = generate_episodes(house, 1, seed=0, task="objectnav")
    env.reset(eps[0])
    _, _, done, info = env.step(STOP)
    assert done and info["metrics"]["success"] == 0.0 and info["metrics"]["spl"] == 0.0


def test_out_of_range_pose_rejected(house):
    env = NavEnv(render=False)
    with pytest.raises(ValueError, match="outside the house"):
        env.reset(_episode(house, (-50.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="finite"):
        env.reset(_episode(house, (float("nan"), 0.0, 0.0)))


def test_is_navigable_off_the_grid_is_false_for_scalars_and_arrays():
    from imaginenav_eval.sim.house_generator import generate_house

    grid = generate_house(0).navgrid
    x0, y0 = grid.origin[0], grid.origin[1]
    h, w = grid.shape
    far_x, far_y = x0 + (w + 5) * grid.resolution, y0 + (h + 5) * grid.resolution
    # scalars beyond either edge (a negative cell used to wrap round to the far side of the grid)
    for x, y in ((far_x, y0 + 1.0), (x0 + 1.0, far_y), (x0 - 0.5, y0 + 1.0), (x0 + 1.0, y0 - 0.5)):
        assert grid.is_navigable(x, y) is False
    rr, cc = np.nonzero(grid.navigable)
    xs, ys = grid.cell_center(rr[0], cc[0])
    assert grid.is_navigable(float(xs), float(ys)) is True
    arr = grid.is_navigable(np.array([float(xs), x0 - 0.5, far_x]), np.array([float(ys), y0 + 1.0, y0 + 1.0]))
    assert arr.tolist() == [True, False, False]


def _reference_distance_field(grid, sources):
    """NavGrid.distance_field as it was written before its in-place rewrite (the same numbers)."""
    import skfmm

    src = sources & grid.navigable
    out = np.full(grid.shape, np.inf)
    comps = np.unique(grid.component[src])
    allowed = np.isin(grid.component, comps) & grid.navigable
    if not (allowed & ~src).any():
        out[src] = 0.0
        return out
    d = skfmm.distance(np.ma.MaskedArray(np.where(src, -1.0, 1.0), mask=~allowed), dx=grid.resolution)
    d = np.where(allowed, np.maximum(np.ma.filled(d, np.inf), 0.0), np.inf)
    d[src] = 0.0
    return np.where(src, 0.0, d + grid.resolution / 2)


@pytest.mark.parametrize("seed", [4, 6])
def test_distance_fields_and_reachability_without_fields(seed):
    """Distance fields are bit-identical to the direct formula (point goals, a pocket region of
    its own — house 6 has a one-cell one — and object view points), and ``goal_reachable`` (a
    region-label test, no fast marching) is true exactly where the goal's field is finite."""
    from imaginenav_eval.sim.episodes import goal_distance_field, goal_reachable

    house = generate_house(seed)
    g = house.navgrid
    pocket = np.argwhere((g.component != g.main_component) & g.navigable)
    assert len(pocket)  # these houses have a region apart from the main one
    eps = generate_episodes(house, 2, seed=1, task="objectnav") + generate_episodes(house, 2, seed=1, task="pointnav")
    px, py = g.cell_center(*pocket[0])
    eps.append(NavEpisode("p", house.scene_id, "pointnav", (0, 0, 0), None, [], 0.0, 0.0,
                          goal_position=(float(px), float(py))))
    rng = np.random.default_rng(seed)
    nav = np.argwhere(g.navigable)
    cells = np.concatenate([nav[rng.choice(len(nav), 150)], pocket[:20], np.argwhere(~g.navigable)[:10]])
    for ep in eps:
        field = goal_distance_field(house, ep)
        if ep.task == "pointnav":
            src = np.zeros(g.shape, bool)
            src[g._snap(*ep.goal_position)] = True
        else:
            src = np.zeros(g.shape, bool)
            for i in ep.goal_object_ids:
                src |= g.view_point_mask(house.object(i).bbox)
        np.testing.assert_array_equal(field, _reference_distance_field(g, src))
        xs, ys = g.cell_center(cells[:, 0], cells[:, 1])
        finite = [math.isfinite(g.lookup(field, x, y)) for x, y in zip(xs, ys)]
        assert [goal_reachable(house, ep, x, y) for x, y in zip(xs, ys)] == finite
        assert any(finite) and not all(finite)


def test_episode_files_are_the_same_bytes_wherever_written(tmp_path, house):
    from imaginenav_eval.sim.episodes import load_episodes, save_episodes

    eps = generate_episodes(house, 2, seed=0, task="pointnav")
    a = save_episodes(tmp_path / "a" / "eps.json.gz", eps, {house.seed: house}).read_bytes()
    b = save_episodes(tmp_path / "b" / "eps.json.gz", eps, {house.seed: house}).read_bytes()
    assert a == b  # (the gzip header used to name a temporary file with a random part)
    assert a[10:19] == b"eps.json\x00"
    assert [e.episode_id for e in load_episodes(tmp_path / "a" / "eps.json.gz")] == [e.episode_id for e in eps]
