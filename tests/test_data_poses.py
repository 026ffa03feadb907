"""Relative-pose maths and sign conventions (imaginenav_data.poses), on hand-made cases."""

import math

import numpy as np
import pytest

from imaginenav_data.poses import (
    compose_pose,
    floor_to_habitat,
    habitat_quaternion_to_yaw,
    habitat_to_floor,
    relative_pose,
    wrap_angle,
    yaw_to_habitat_quaternion,
)

UP = math.pi / 2  # facing +y


@pytest.mark.parametrize(
    "b, expected",
    [
        ((1.0, 0.0, UP), (1.0, 0.0, 0.0)),  # a point to the +x of an agent facing +y is on its RIGHT
        ((-1.0, 0.0, UP), (-1.0, 0.0, 0.0)),  # ... and -x is on its left
        ((0.0, 2.0, UP), (0.0, 2.0, 0.0)),  # straight ahead: dy forward
        ((0.0, -0.5, UP), (0.0, -0.5, 0.0)),  # behind
        ((0.0, 0.0, math.pi), (0.0, 0.0, UP)),  # turned to face -x = turned LEFT: dtheta > 0
        ((0.0, 0.0, 0.0), (0.0, 0.0, -UP)),  # turned to face +x = turned right: dtheta < 0
        ((1.0, 1.0, UP + math.radians(30)), (1.0, 1.0, math.radians(30))),
    ],
)
def test_relative_pose_agent_at_origin_facing_plus_y(b, expected):
    np.testing.assert_allclose(relative_pose((0.0, 0.0, UP), b), expected, atol=1e-12)


def test_relative_pose_agent_facing_plus_x_and_translated():
    a = (2.0, 3.0, 0.0)  # facing +x
    np.testing.assert_allclose(relative_pose(a, (2.0, 4.0, 0.0)), (-1.0, 0.0, 0.0), atol=1e-12)  # +y is LEFT
    np.testing.assert_allclose(relative_pose(a, (2.0, 2.0, 0.0)), (1.0, 0.0, 0.0), atol=1e-12)  # -y is right
    np.testing.assert_allclose(relative_pose(a, (5.0, 3.0, 0.0)), (0.0, 3.0, 0.0), atol=1e-12)


def test_relative_pose_facing_minus_y():
    a = (0.0, 0.0, -UP)  # facing -y: its right is -x
    np.testing.assert_allclose(relative_pose(a, (-1.0, -1.0, -UP)), (1.0, 1.0, 0.0), atol=1e-12)


def test_dtheta_wraps_at_pi():
    d = relative_pose((0, 0, math.radians(170)), (0, 0, math.radians(-170)))[2]
    assert d == pytest.approx(math.radians(20))
    d = relative_pose((0, 0, math.radians(-170)), (0, 0, math.radians(170)))[2]
    assert d == pytest.approx(math.radians(-20))
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)  # [-pi, pi)
    assert wrap_angle(-math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(3 * math.pi + 0.25) == pytest.approx(-math.pi + 0.25)
    np.testing.assert_allclose(wrap_angle(np.array([0.0, 2 * math.pi, -2.5 * math.pi])), [0.0, 0.0, -0.5 * math.pi],
                               atol=1e-12)


def test_relative_pose_broadcasts_and_inverts_compose():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(-5, 5, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
    b = np.column_stack([rng.uniform(-5, 5, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
    rel = relative_pose(a, b)
    assert rel.shape == (50, 3)
    back = compose_pose(a, rel)
    np.testing.assert_allclose(back[:, :2], b[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 2] - b[:, 2]), 0.0, atol=1e-9)
    # the distance is frame-independent
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), np.hypot(*(b[:, :2] - a[:, :2]).T), atol=1e-9)


def test_habitat_conventions_by_hand():
    # identity rotation: the agent looks along Habitat -z = floor +y
    assert habitat_quaternion_to_yaw([0, 0, 0, 1]) == pytest.approx(UP)
    # a TurnLeft of 30 degrees is a rotation about +y by +30 degrees
    h = math.radians(15)
    assert habitat_quaternion_to_yaw([0, math.sin(h), 0, math.cos(h)]) == pytest.approx(UP + math.radians(30))
    # 180 degrees about y: looking along +z = floor -y
    assert habitat_quaternion_to_yaw([0, 1, 0, 0]) == pytest.approx(-UP)
    pose = habitat_to_floor([1.0, 0.7, -2.0], [0, 0, 0, 1])
    np.testing.assert_allclose(pose, (1.0, 2.0, UP))


def test_habitat_round_trip():
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.uniform(-10, 10, (100, 2)), rng.uniform(-math.pi, math.pi, 100)])
    pos, quat = floor_to_habitat(poses, height=0.3)
    np.testing.assert_allclose(pos[:, 1], 0.3)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0)
    back = habitat_to_floor(pos, quat)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(back[:, 2] - poses[:, 2]), 0.0, atol=1e-9)
    np.testing.assert_allclose(habitat_quaternion_to_yaw(yaw_to_habitat_quaternion(poses[:, 2])),
                               wrap_angle(poses[:, 2]), atol=1e-9)


def test_habitat_moving_forward_is_minus_z():
    # Moving 0.25 m forward from identity rotation: Habitat z decreases, floor y increases, dy = +0.25
    a = habitat_to_floor([0, 0, 0], [0, 0, 0, 1])
    b = habitat_to_floor([0, 0, -0.25], [0, 0, 0, 1])
    np.testing.assert_allclose(relative_pose(a, b), (0, 0.25, 0), atol=1e-12)
