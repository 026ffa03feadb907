"""The pinhole camera model used to draw waypoints into observations (HFOV 79°, height 0.88 m).

Camera frame: x right, y down, z forward; a ground point at ``(dx right, dy forward)`` in the
agent frame sits ``height`` metres below the camera. ``pitch`` is positive when looking up.
Image coordinates are continuous: ``u`` in [0, width] from the left edge, ``v`` in [0, height]
from the top edge (pixel ``i`` covers [i, i + 1)). HFOV spans the full image width; pixels are
square in the source frame (``src_size``), so after an anisotropic resize ``fy != fx``.
"""

from __future__ import annotations

import math

HFOV_DEG = 79.0
CAMERA_HEIGHT_M = 0.88


def focal_lengths(width: int, height: int, hfov_deg: float = HFOV_DEG, src_size: tuple[int, int] | None = None):
    """(fx, fy) in pixels of a ``width`` x ``height`` image; ``src_size`` = (src_width, src_height)."""
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    if src_size is None:
        fy = fx
    else:
        sw, sh = src_size
        fy = (sw / 2.0) / math.tan(math.radians(hfov_deg) / 2.0) * (height / sh)
    return fx, fy


def project_ground_point(dx: float, dy: float, width: int, height: int, *, hfov_deg: float = HFOV_DEG,
                         camera_height: float = CAMERA_HEIGHT_M, pitch_deg: float = 0.0,
                         src_size: tuple[int, int] | None = None):
    """Project the floor point ``(dx, dy)`` → ``(u, v, in_front)``.

    ``in_front`` is False when the point is behind the camera plane (then ``u, v`` are None).
    The caller checks whether ``(u, v)`` falls inside the image.
    """
    p = math.radians(pitch_deg)
    xc = dx
    yc = camera_height * math.cos(p) + dy * math.sin(p)
    zc = -camera_height * math.sin(p) + dy * math.cos(p)
    if zc <= 1e-6:
        return None, None, False
    fx, fy = focal_lengths(width, height, hfov_deg, src_size)
    return width / 2.0 + fx * xc / zc, height / 2.0 + fy * yc / zc, True


def border_arrow(dx: float, dy: float, width: int, height: int, u=None, v=None, margin: float = 4.0):
    """Where to draw an arrow for a waypoint that is off-screen: ``(tip_u, tip_v, dir_u, dir_v)``.

    For a point in front (projection ``u, v`` given), the arrow points from the image centre
    towards the projection; for a point behind, towards ``(dx, -dy)`` (right = +u, forward = up).
    The tip lies ``margin`` pixels inside the border.
    """
    cu, cv = width / 2.0, height / 2.0
    if u is not None and v is not None:
        du, dv = u - cu, v - cv
    else:
        du, dv = dx, -dy
    norm = math.hypot(du, dv)
    if norm < 1e-9:
        du, dv, norm = 0.0, 1.0, 1.0
    du, dv = du / norm, dv / norm
    half_w, half_h = cu - margin, cv - margin
    s = min(half_w / abs(du) if abs(du) > 1e-9 else math.inf, half_h / abs(dv) if abs(dv) > 1e-9 else math.inf)
    return cu + du * s, cv + dv * s, du, dv
