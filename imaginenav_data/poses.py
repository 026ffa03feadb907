"""Pose conventions and relative-pose maths: the one place where the sign conventions live.

Floor frame (used everywhere in imaginenav):
    a pose is ``(x, y, yaw)`` in metres and radians on the 2D floor plane, z up,
    ``yaw`` measured counter-clockwise from the +x axis. The agent looks along
    ``forward = (cos yaw, sin yaw)``; its right-hand side is ``right = (sin yaw, -cos yaw)``.

Where2Imagine target ``P_t+T = (dx, dy, dtheta)`` of a pose ``b`` seen from pose ``a``:
    ``dx``      lateral displacement, positive to the agent's RIGHT,
    ``dy``      longitudinal displacement, positive FORWARD,
    ``dtheta``  heading change ``yaw_b - yaw_a`` wrapped to [-pi, pi), positive = turned LEFT.

Habitat frame (Habitat-Sim, Habitat-Web replays, ObjectNav episode JSON):
    positions ``[x, y, z]`` with y up and the agent looking along -z at zero rotation;
    rotations are quaternions stored ``[x, y, z, w]`` about the y axis.
    Mapping: ``floor_x = hab_x``, ``floor_y = -hab_z``, ``yaw = phi + pi/2`` where ``phi`` is
    the rotation angle about +y (a Habitat TurnLeft increases ``phi`` and so ``yaw``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "wrap_angle",
    "relative_pose",
    "compose_pose",
    "habitat_to_floor",
    "floor_to_habitat",
    "yaw_to_habitat_quaternion",
    "habitat_quaternion_to_yaw",
    "habitat_rotation_tilt_deg",
    "habitat_rotation_problem",
    "MAX_TILT_DEG",
    "zup_quaternion_to_yaw",
    "zup_rotation_tilt_deg",
    "zup_rotation_problem",
]

TWO_PI = 2.0 * math.pi
MAX_TILT_DEG = 1.0  # a floor-plane agent turns about the vertical only; more tilt than this is bad data
QUAT_NORM_TOLERANCE = 0.01


def wrap_angle(angle):
    """Wrap angles (scalar or array, radians) to [-pi, pi)."""
    a = np.asarray(angle, dtype=np.float64)
    out = (a + math.pi) % TWO_PI - math.pi
    if out.ndim == 0:
        return float(out)
    return out


def relative_pose(pose_a, pose_b):
    """Pose ``b`` expressed in the frame of pose ``a`` as ``(dx right, dy forward, dtheta left)``.

    Both arguments are ``(..., 3)`` arrays (or 3-sequences) of ``(x, y, yaw)``; broadcasting
    applies. Returns float64 of shape ``(..., 3)``.
    """
    a = np.asarray(pose_a, dtype=np.float64)
    b = np.asarray(pose_b, dtype=np.float64)
    if a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError("poses must have a last dimension of 3 (x, y, yaw)")
    ex = b[..., 0] - a[..., 0]
    ey = b[..., 1] - a[..., 1]
    c = np.cos(a[..., 2])
    s = np.sin(a[..., 2])
    forward = ex * c + ey * s
    right = ex * s - ey * c
    dtheta = wrap_angle(b[..., 2] - a[..., 2])
    return np.stack([right, forward, np.asarray(dtheta)], axis=-1)


def compose_pose(pose_a, rel):
    """Inverse of :func:`relative_pose`: the absolute pose reached by ``rel`` from ``pose_a``."""
    a = np.asarray(pose_a, dtype=np.float64)
    r = np.asarray(rel, dtype=np.float64)
    c = np.cos(a[..., 2])
    s = np.sin(a[..., 2])
    x = a[..., 0] + r[..., 1] * c + r[..., 0] * s
    y = a[..., 1] + r[..., 1] * s - r[..., 0] * c
    yaw = wrap_angle(a[..., 2] + r[..., 2])
    return np.stack([x, y, np.asarray(yaw)], axis=-1)


def habitat_quaternion_to_yaw(quat_xyzw):
    """Floor-frame yaw of a Habitat rotation quaternion ``[x, y, z, w]`` (rotation about +y).

    Any tilt component is ignored: the heading is taken from where the rotated -z axis points
    in the floor plane (check tilt with :func:`habitat_rotation_problem`). A quaternion that is
    not quite unit length is normalised first.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError("a Habitat quaternion has 4 components [x, y, z, w]")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    off = (np.abs(norm - 1.0) > 1e-9) & (norm > 0)  # normalise near-unit ones; unit ones stay bit-exact
    if off.any():
        q = np.where(off, q / np.where(norm > 0, norm, 1.0), q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # Rotated -z axis: -(third column of the rotation matrix).
    fx = -(2.0 * (x * z + w * y))
    fz = -(1.0 - 2.0 * (x * x + y * y))
    # floor frame: (X, Y) = (hab_x, -hab_z)
    yaw = np.arctan2(-fz, fx)
    return wrap_angle(yaw)


def habitat_rotation_tilt_deg(quat_xyzw):
    """Tilt in degrees of a Habitat rotation ``[x, y, z, w]``: the angle between the rotated up
    axis (+y) and the vertical. 0 for a pure heading rotation (about +y). The quaternion is
    normalised first; an all-zero one gives NaN."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y, z, w = np.moveaxis(q / norm, -1, 0)
    up_y = 1.0 - 2.0 * (x * x + z * z)  # y component of the rotated +y axis
    return np.degrees(np.arccos(np.clip(up_y, -1.0, 1.0)))


def habitat_rotation_problem(quat_xyzw, max_tilt_deg: float = MAX_TILT_DEG):
    """``None`` if every rotation ``(..., 4)`` is a usable floor-plane heading, else
    ``(index, problem)`` for the first that is not: non-finite, not a unit quaternion (e.g.
    ``[0, 0, 0, 0]``), or tilted more than ``max_tilt_deg`` about a non-vertical axis."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4)
    return _quaternion_problem(q, habitat_rotation_tilt_deg, max_tilt_deg, None)


def _quaternion_problem(q, tilt_deg, max_tilt_deg: float, frame: str | None):
    """The first unusable rotation of ``q`` (N, 4) as ``(index, problem)``, else None; ``tilt_deg``
    gives each rotation's tilt off the vertical of its frame (named in the message when given)."""
    for i, row in enumerate(q):
        if not np.isfinite(row).all():
            return i, "rotation is NaN or infinite"
        norm = float(np.linalg.norm(row))
        if norm < 1e-6:
            return i, f"rotation {row.tolist()} is not a rotation (all-zero quaternion)"
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            return i, f"rotation {row.tolist()} is not a unit quaternion (norm {norm:.4g})"
    tilt = np.asarray(tilt_deg(q)).reshape(-1)
    bad = np.nonzero(tilt > max_tilt_deg)[0]
    if bad.size:
        i = int(bad[0])
        return i, (f"rotation {q[i].tolist()} tilts the agent {tilt[i]:.1f} degrees off the vertical"
                   f"{'' if frame is None else ' of the ' + frame} "
                   f"(more than {max_tilt_deg:g}: not a floor-plane agent; camera pitch belongs to the sensor)")
    return None


# ----------------------------------------------------------------- z-up (ROS REP-103) quaternions
# A z-up pose (ROS REP-103: x forward, y left, z up; odometry / tf / nav_msgs) is already in the
# floor frame: floor (x, y) = (x, y) and yaw is the rotation about +z, counter-clockwise.


def zup_quaternion_to_yaw(quat_xyzw):
    """Floor-frame yaw of a z-up quaternion ``[x, y, z, w]`` (ROS order): the heading of the
    rotated +x axis in the x-y plane. A near-unit quaternion is normalised first."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError("a quaternion has 4 components [x, y, z, w]")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(norm > 0, norm, 1.0)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return wrap_angle(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def zup_rotation_tilt_deg(quat_xyzw):
    """Angle in degrees between the rotated +z axis of a z-up quaternion ``[x, y, z, w]`` and the vertical."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y, z, w = np.moveaxis(q / norm, -1, 0)
    up_z = 1.0 - 2.0 * (x * x + y * y)  # z component of the rotated +z axis
    return np.degrees(np.arccos(np.clip(up_z, -1.0, 1.0)))


def zup_rotation_problem(quat_xyzw, max_tilt_deg: float = MAX_TILT_DEG):
    """Like :func:`habitat_rotation_problem` for z-up quaternions ``[x, y, z, w]``."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4)
    return _quaternion_problem(q, zup_rotation_tilt_deg, max_tilt_deg, "z-up frame")


def yaw_to_habitat_quaternion(yaw):
    """Habitat quaternion ``[x, y, z, w]`` for a floor-frame yaw (rotation about +y only)."""
    phi = np.asarray(yaw, dtype=np.float64) - math.pi / 2.0
    half = phi / 2.0
    zeros = np.zeros_like(half)
    q = np.stack([zeros, np.sin(half), zeros, np.cos(half)], axis=-1)
    return q


def habitat_to_floor(position_xyz, quat_xyzw):
    """Habitat position ``[x, y, z]`` and quaternion ``[x, y, z, w]`` → floor pose ``(x, y, yaw)``.

    The height (Habitat y) is dropped; use ``position[..., 1]`` if you need it.
    """
    p = np.asarray(position_xyz, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError("a Habitat position has 3 components [x, y, z]")
    yaw = np.asarray(habitat_quaternion_to_yaw(quat_xyzw))
    return np.stack([p[..., 0], -p[..., 2], yaw], axis=-1)


def floor_to_habitat(pose, height: float = 0.0):
    """Floor pose ``(x, y, yaw)`` → (Habitat position ``[x, height, -y]``, quaternion ``[x, y, z, w]``)."""
    p = np.asarray(pose, dtype=np.float64)
    pos = np.stack([p[..., 0], np.full_like(p[..., 0], height), -p[..., 1]], axis=-1)
    return pos, yaw_to_habitat_quaternion(p[..., 2])
