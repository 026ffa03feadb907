"""Imagination: one candidate waypoint per panorama view (the paper's Where2Imagine step).

Kinds (the paper's ablation rows):

* ``where2imagine`` — a Where2Imagine model predicts ``(dx right, dy forward, dtheta left)`` in
  each view's frame, all 6 views in one batch (``predictor.predict(rgb (6, H, W, 3) uint8) ->
  (6, 3)``, e.g. :class:`imaginenav_train.inference.Where2ImaginePredictor`); the prediction is
  composed with view ``i``'s heading (agent yaw + 60° * i) into an odometry-frame pose.
* ``uniform`` — ``distance`` metres (2.0) straight along each view's heading (no Where2Imagine).
* ``uniform-w2i`` — ``uniform`` at the Where2Imagine checkpoint's mean predicted waypoint distance on
  its validation pairs (``val_pred_distance_m`` in the checkpoint's metrics): the control that asks
  whether Where2Imagine helps by more than the length of its steps.
* ``train-mean`` — the "mean predictor": every view gets the Where2Imagine run's train-mean target
  (``target_mean`` of its checkpoint), the waypoint a model that learned nothing from the image would
  predict. With ``uniform-w2i`` it is the control for what the model learns from the view.
* ``none`` — no imagination: the current views themselves are the options (their rgb / depth /
  semantic / instance are copied from the panorama, so an NVS leaves them as they are), with the
  waypoint ``distance`` metres ahead of each view.

Every waypoint then goes through the same **depth pull-back**, which uses only what the agent
itself perceived (its panorama's depth; never the simulator's navigation grid):

1. **Which pixels.** Every pixel of the 6 panorama depth images (z-depth ``z`` in metres, pinhole
   from :class:`Intrinsics`, view ``v`` turned left by 60° * v) is unprojected: lateral
   ``x = (col + 0.5 - cx) / fx * z``, height above the floor ``camera_height - (row + 0.5 - cy) /
   fy * z``, horizontal range along its own ray ``hypot(x, z)`` (the z-depth converted to range).
   Floor-height rows are excluded: a point below ``floor_clearance`` (0.1 m) is floor, one above
   ``max_obstacle_height`` (1.5 m) passes over the agent (ceiling, lintels); neither blocks it.
   A pixel reading the far clip (5.0 m) means "nothing within 5 m along this ray": it is no
   obstacle (so a direction where only far-clip pixels lie keeps its waypoint, even beyond 5 m).
   A pixel reading the near clip (0.5 m) means "0.5 m or nearer": it is placed at a z-depth of
   0.3 m (``NEAR_CLIP_AS``, between the agent's radius and the clip), so a waypoint heading into
   a surface too near to measure stops short of it while one moving along it is not blocked.
   A pixel reading 0 has no measurement (a noisy depth sensor's dropped pixel, ``--depth-noise``;
   the clean simulator never gives 0): no obstacle either.
2. **Which of them are in the way.** The agent is a disc of radius ``margin`` (its radius, 0.18 m)
   moving along the waypoint's bearing. The pixels that measure free space along that ray are
   those whose floor-plane point lies within ``margin`` of the ray ahead of the agent: in the view
   facing the bearing, the column band around the column the bearing projects to
   (``cx + fx * tan(alpha)``) that is ``atan(margin / range)`` wide on each side at each range — so
   wide near the agent (and reaching into the neighbouring views) and a few columns far away.
3. **The free distance** ``s`` is how far the disc's centre moves along the ray before its rim
   touches the first such point: ``min(along - sqrt(margin**2 - perp**2))`` (``along`` / ``perp``
   the point's coordinates along / across the ray; ``inf`` when none is in the way). A waypoint
   farther than ``s`` is moved back along its own ray to ``s``: its centre stops with the agent's
   rim ``margin`` in front of the obstacle. The heading ``dtheta`` is kept; ``Option.raw_rel`` keeps
   the prediction, ``Option.rel`` / ``Option.pose`` the result, ``Option.pulled_back`` whether it
   moved.

Known limits (measured on grid-val starts against the simulator's inflated grid, which the agent
never reads), over 120 rays of 20 grid-val starts: the free distance is accurate to a grid cell
(median 3 cm over, 5th / 95th percentiles -0.24 / +0.09 m); it is too long where the obstacle lies
in the camera's blind zone (below the lower image edge within ~1 m, which the other views do not
see either), and short next to near-clip readings (the surface is assumed at 0.3 m).
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.poses import compose_pose
from imaginenav_eval.agent.types import N_VIEWS, VIEW_STEP, Intrinsics, Option, Variant, choose_variant, view_pose

AGENT_RADIUS = 0.18


# ----------------------------------------------------------------------------- the pull-back


NEAR_CLIP_AS = 0.3  # z-depth (m) assumed for a near-clip reading ("0.5 m or nearer"): between the
# agent's radius (no surface can be nearer to a free agent) and the clip; 0.5 let imagined cameras pass
# through walls 0.2-0.4 m away, 0.2 blocked motion along them (measured on grid-val starts)


def obstacle_points(pano_depth: np.ndarray, intr: Intrinsics, floor_clearance: float = 0.1,
                    max_obstacle_height: float = 1.5, near_clip_as: float = NEAR_CLIP_AS) -> np.ndarray:
    """The obstacle points the panorama's depth measured, ``(N, 2)`` float32 ``(x right, y forward)``
    metres in the agent's frame (see the module docstring for which pixels count)."""
    d = np.asarray(pano_depth, np.float32)
    if d.ndim != 3 or d.shape[0] != N_VIEWS:
        raise ValueError(f"panorama depth must be ({N_VIEWS}, H, W), got shape {d.shape}")
    lo_clip = intr.depth_range[0]
    if lo_clip > 0 and near_clip_as < lo_clip:
        # "this near or nearer"; 0 is no reading (a noisy sensor's dropped pixel), not a near obstacle
        d = np.where((d > 0) & (d <= lo_clip + 1e-4), np.float32(near_clip_as), d)
    _, h, w = d.shape
    lo, hi = intr.depth_range
    cols = (np.arange(w, dtype=np.float32) + 0.5 - intr.cx) / intr.fx  # x / z per column
    rows = (np.arange(h, dtype=np.float32) + 0.5 - intr.cy) / intr.fy  # (down) / z per row
    height = intr.camera_height - rows[None, :, None] * d
    far = d >= hi - 1e-4  # the far clip: "at least that far", nothing within range
    keep = np.isfinite(d) & (d > 0) & ~far & (height >= floor_clearance) & (height <= max_obstacle_height)
    a = (VIEW_STEP * np.arange(d.shape[0])).astype(np.float32)  # view v is turned left by 60 deg * v
    # view forward = (-sin a, cos a), view right = (cos a, sin a) in the agent frame (x right, y forward)
    out = np.empty((int(keep.sum()), 2), np.float32)
    k = 0
    for v in range(d.shape[0]):
        z = d[v][keep[v]]
        xc = np.broadcast_to(cols, (h, w))[keep[v]] * z
        ca, sa = math.cos(a[v]), math.sin(a[v])
        out[k:k + len(z), 0] = -sa * z + ca * xc
        out[k:k + len(z), 1] = ca * z + sa * xc
        k += len(z)
    return out


def free_distance(points: np.ndarray, bearing: float, margin: float = AGENT_RADIUS) -> float:
    """How far (metres) a disc of radius ``margin`` centred on the agent can move along the ray at
    ``bearing`` (radians, + left of the agent's heading) before it touches one of ``points``
    (from :func:`obstacle_points`); ``inf`` when none lies in its way."""
    if len(points) == 0:
        return math.inf
    ux, uy = -math.sin(bearing), math.cos(bearing)
    along = points[:, 0] * ux + points[:, 1] * uy
    perp = np.abs(points[:, 0] * uy - points[:, 1] * ux)
    hit = (perp < margin) & (along > 0)
    if not hit.any():
        return math.inf
    touch = along[hit] - np.sqrt(margin * margin - perp[hit] ** 2)
    return float(max(0.0, touch.min()))


def pull_back(rel_view, view_index: int, points: np.ndarray, margin: float = AGENT_RADIUS) -> tuple[np.ndarray, bool]:
    """Pull a waypoint ``rel_view = (dx, dy, dtheta)`` given in view ``view_index``'s frame back
    to where the agent's disc first touches an obstacle point on the way (``points`` from
    :func:`obstacle_points`). Returns ``(rel, moved)``; the heading ``dtheta`` is kept."""
    r = np.asarray(rel_view, np.float64).copy()
    d = math.hypot(r[0], r[1])
    if d < 1e-9:
        return r, False
    bearing = VIEW_STEP * view_index + math.atan2(-r[0], r[1])  # left of the agent's heading
    allowed = free_distance(points, bearing, margin)
    if d <= allowed:
        return r, False
    k = allowed / d
    r[0] *= k
    r[1] *= k
    return r, True


# ----------------------------------------------------------------------------- imaginations


class Imagination:
    """Base: turns per-view ``rel`` proposals into pulled-back odometry-frame options."""

    name = "imagination"
    privileged: list[str] = []

    def __init__(self, margin: float = AGENT_RADIUS, floor_clearance: float = 0.1,
                 max_obstacle_height: float = 1.5):
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.margin = float(margin)
        self.floor_clearance = float(floor_clearance)
        self.max_obstacle_height = float(max_obstacle_height)
        self.privileged = []

    def raw_proposals(self, pano: dict, intr: Intrinsics) -> np.ndarray:
        raise NotImplementedError

    def propose(self, pano: dict, agent_pose, intr: Intrinsics) -> list[Option]:
        """Six options (one per panorama view), poses in the odometry frame."""
        depth = np.asarray(pano["depth"])
        if depth.shape[0] != N_VIEWS:
            raise ValueError(f"panorama depth must have {N_VIEWS} views, got shape {depth.shape}")
        raw = np.asarray(self.raw_proposals(pano, intr), np.float64)
        if raw.shape != (N_VIEWS, 3) or not np.isfinite(raw).all():
            raise ValueError(f"{self.name}: proposals must be {N_VIEWS} finite (dx, dy, dtheta) rows, "
                             f"got shape {raw.shape}")
        points = obstacle_points(depth, intr, self.floor_clearance, self.max_obstacle_height)
        # only points the farthest waypoint's disc could reach matter
        reach = float(np.hypot(raw[:, 0], raw[:, 1]).max()) + self.margin
        points = points[(points[:, 0] ** 2 + points[:, 1] ** 2) <= reach * reach]
        options = []
        for i in range(N_VIEWS):
            rel, moved = pull_back(raw[i], i, points, margin=self.margin)
            pose = compose_pose(view_pose(agent_pose, i), rel)
            options.append(Option(index=i, rel=rel, pose=pose, raw_rel=raw[i].copy(), pulled_back=moved))
        return options


class Where2ImagineImagination(Imagination):
    name = "where2imagine"

    def __init__(self, predictor, **kw):
        super().__init__(**kw)
        if predictor is None or not callable(getattr(predictor, "predict", None)):
            raise ValueError("imagination 'where2imagine' needs a predictor with .predict(rgb (6,H,W,3)) -> (6,3) "
                             "(a Where2Imagine checkpoint)")
        self.predictor = predictor

    def raw_proposals(self, pano, intr):
        rgb = np.asarray(pano["rgb"])
        out = self.predictor.predict(rgb)  # one batch of 6
        return np.asarray(out, np.float64)


class UniformImagination(Imagination):
    name = "uniform"

    def __init__(self, distance: float = 2.0, **kw):
        super().__init__(**kw)
        if not (math.isfinite(distance) and distance > 0):
            raise ValueError(f"distance must be a positive number of metres, got {distance}")
        self.distance = float(distance)

    def raw_proposals(self, pano, intr):
        raw = np.zeros((N_VIEWS, 3))
        raw[:, 1] = self.distance
        return raw


def _checkpoint_name(predictor) -> str:
    cfg = getattr(predictor, "config", None) or {}
    return str(cfg.get("data") and f"the checkpoint trained on {cfg['data']}" or "the Where2Imagine checkpoint")


def predicted_distance(config: dict | None) -> float | None:
    """The mean predicted waypoint distance (m) a Where2Imagine checkpoint config records for its val pairs
    (``val_pred_distance_m`` of its epoch's metrics), or None when it records none (older checkpoints)."""
    dist = ((config or {}).get("val") or {}).get("val_pred_distance_m")
    return float(dist) if isinstance(dist, (int, float)) and math.isfinite(dist) and dist > 0 else None


class UniformW2IImagination(UniformImagination):
    """``uniform`` at the Where2Imagine checkpoint's mean predicted distance on its val pairs."""

    name = "uniform-w2i"

    def __init__(self, predictor, **kw):
        from imaginenav_data.errors import UserError

        cfg = getattr(predictor, "config", None)
        if cfg is None:
            raise ValueError("imagination 'uniform-w2i' needs a Where2Imagine predictor (its checkpoint's metrics)")
        dist = predicted_distance(cfg)
        if dist is None:
            raise UserError(f"--imagination uniform-w2i: {_checkpoint_name(predictor)} records no mean predicted "
                            "distance (val_pred_distance_m; checkpoints made before it was recorded): retrain it, "
                            "or use --imagination uniform --uniform-distance METRES")
        super().__init__(distance=dist, **kw)


class TrainMeanImagination(Imagination):
    """Every view gets the Where2Imagine run's train-mean waypoint (the mean-predictor control)."""

    name = "train-mean"

    def __init__(self, predictor, **kw):
        super().__init__(**kw)
        mean = getattr(predictor, "target_mean", None)
        if mean is None or np.asarray(mean).shape != (3,) or not np.isfinite(mean).all():
            raise ValueError("imagination 'train-mean' needs a Where2Imagine predictor with its target_mean")
        self.mean = np.asarray(mean, np.float64).copy()

    def raw_proposals(self, pano, intr):
        return np.tile(self.mean, (N_VIEWS, 1))


class NoImagination(UniformImagination):
    """The current views are the options (their images are the panorama's), waypoints ahead."""

    name = "none"

    def propose(self, pano, agent_pose, intr):
        options = super().propose(pano, agent_pose, intr)
        for o in options:
            i = o.index
            o.rgb = np.asarray(pano["rgb"][i]).copy()
            o.depth = np.asarray(pano["depth"][i]).copy()
            for k in ("semantic", "instance"):
                if k in pano:
                    setattr(o, k, np.asarray(pano[k][i]).copy())
            o.hole_fraction = 0.0
        return options


def _distance(spec) -> dict:
    return {"distance": spec.uniform_distance}


# the family's table (see :class:`imaginenav_eval.agent.types.Variant`)
IMAGINATIONS = {
    "where2imagine": Variant(Where2ImagineImagination, "the trained Where2Imagine ResNet-18: one waypoint per view",
                             needs=("predictor",)),
    "uniform": Variant(UniformImagination, "--uniform-distance metres along each view (the no-Where2Imagine row)",
                       spec_options=_distance),
    "uniform-w2i": Variant(UniformW2IImagination, "uniform at the --w2i checkpoint's mean predicted distance (a "
                           "control)", needs=("predictor",)),
    "train-mean": Variant(TrainMeanImagination, "every view gets the --w2i run's train-mean waypoint (the "
                          "mean-predictor control)", needs=("predictor",)),
    "none": Variant(NoImagination, "the current views, --uniform-distance ahead (the no-imagination row)",
                    spec_options=_distance),
}


def make_imagination(kind: str, predictor=None, distance: float = 2.0, margin: float = AGENT_RADIUS) -> Imagination:
    """``where2imagine``, ``uniform-w2i``, ``train-mean`` (need ``predictor``) | ``uniform`` | ``none``
    (:data:`IMAGINATIONS`)."""
    v = choose_variant(IMAGINATIONS, kind, "--imagination")
    opts = {"predictor": predictor} if "predictor" in v.needs else {"distance": distance}
    return v.factory(**opts, margin=margin)
