"""The Where2Imagine pair rule: which (O_t, P_t+T) pairs an episode gives, and why other frames are dropped.

The pair rule (paper, "Future-View Imagination"), for every frame ``t`` of an episode of ``n`` frames:

1. **horizon** — the target frame ``t + T`` must exist (``t + T < n``); frames without one are
   counted as ``dropped_horizon``;
2. **depth** — O_t is kept only if its mean normalised depth ``d(O_t) >= min_mean_depth``
   (Habitat's convention: ``(clip(depth, lo, hi) - lo) / (hi - lo)`` averaged over the image,
   ``depth_range = (lo, hi)`` metres); counted as ``dropped_depth``;
3. **heading** — ``P_t+T = relative_pose(pose[t], pose[t + T])`` (Δx right, Δy forward, Δθ left,
   radians; :mod:`imaginenav_data.poses`) is kept only if ``|Δθ| <= max_dtheta`` (with a 1e-6 rad
   tolerance, so an exact 30° turn survives float noise); counted as ``dropped_dtheta``. Δθ is
   wrapped to [-180°, 180°): eleven 30° turns on the spot (330°) count as -30° — the viewpoint
   change the novel-view model sees — and pass;
4. **displacement** — optional (``min_displacement_m``, default 0 = off): keep only if
   ``hypot(Δx, Δy) >= min_displacement_m``; counted as ``dropped_displacement``. It removes the
   look-around pairs that end where they started.

Filters are applied and counted in that order, each frame in exactly one bucket:
``frames = dropped_horizon + dropped_depth + dropped_dtheta + dropped_displacement + kept``.

:func:`select_pairs` applies it to one episode (``pose``, ``depth``) under a :class:`PairOptions`;
the dataset builder that runs it over a whole input is :mod:`imaginenav_data.pairs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from imaginenav_data import encoding
from imaginenav_data.errors import UserError
from imaginenav_data.poses import relative_pose

DTHETA_TOLERANCE_RAD = 1e-6
FILTER_ORDER = ("horizon", "depth", "dtheta", "displacement")
DROP_KEYS = tuple(f"dropped_{f}" for f in FILTER_ORDER)


@dataclass(frozen=True)
class PairOptions:
    """The pair rule and how pair images are stored."""

    horizon: int = 11
    min_mean_depth: float = 0.3
    depth_range: tuple[float, float] = (0.5, 5.0)
    max_dtheta_deg: float = 30.0
    min_displacement_m: float = 0.0  # 0 = off
    image_size: tuple[int, int] | None = None  # (width, height); None keeps the source size
    rgb_output: str = "png"  # "png" bytes (parquet output), "array" (LeRobot output) or "none" (counts only)
    png_level: int = encoding.PNG_LEVEL
    # how T is counted: "none" = recorded frames (the paper's data: one frame per discrete step);
    # "steps" = keyframes, a new one each time the agent has moved >= step_distance_m or turned
    # >= step_turn_deg since the last (for continuous recordings); horizon_m = the first frame at
    # least this many metres of path later (instead of T frames)
    resample: str = "none"
    step_distance_m: float = 0.25
    step_turn_deg: float = 30.0
    horizon_m: float | None = None
    resize: str = "stretch"  # stretch | crop | pad, when --image-size changes the aspect ratio
    with_target_image: bool = False  # also store the image of O_t+T (for novel-view synthesis)

    def drop_keys(self) -> tuple[str, ...]:
        return tuple(f"dropped_{f}" for f in self.filter_order())

    def filter_order(self) -> tuple[str, ...]:
        return (("resample",) if self.resample == "steps" else ()) + FILTER_ORDER

    def check(self) -> "PairOptions":
        if self.horizon < 1:
            raise UserError(f"--horizon must be >= 1, got {self.horizon}")
        if self.resample not in ("none", "steps"):
            raise UserError(f"unknown --resample {self.resample!r} (choose none or steps)")
        if not (math.isfinite(self.step_distance_m) and self.step_distance_m > 0):
            raise UserError(f"--step-distance must be > 0 metres, got {self.step_distance_m}")
        if not (math.isfinite(self.step_turn_deg) and 0 < self.step_turn_deg <= 180):
            raise UserError(f"--step-turn must be in (0, 180] degrees, got {self.step_turn_deg}")
        if self.horizon_m is not None:
            if not (math.isfinite(self.horizon_m) and self.horizon_m > 0):
                raise UserError(f"--horizon-m must be > 0 metres, got {self.horizon_m}")
            if self.resample != "none":
                raise UserError("--horizon-m and --resample steps are two ways to set the horizon: pass one")
        if self.resize not in encoding.RESIZE_MODES:
            raise UserError(f"unknown --resize {self.resize!r} (choose {', '.join(encoding.RESIZE_MODES)})")
        lo, hi = self.depth_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise UserError(f"--depth-range must be MIN,MAX metres with 0 <= MIN < MAX, got {lo},{hi}")
        if not (0.0 <= self.min_mean_depth <= 1.0):
            raise UserError(f"--min-mean-depth is a normalised depth in [0, 1], got {self.min_mean_depth}")
        if not (0.0 <= self.max_dtheta_deg <= 180.0):
            raise UserError(f"--max-dtheta must be in [0, 180] degrees, got {self.max_dtheta_deg}")
        if not (math.isfinite(self.min_displacement_m) and self.min_displacement_m >= 0.0):
            raise UserError(f"--min-displacement must be >= 0 metres, got {self.min_displacement_m}")
        if self.image_size is not None and min(self.image_size) < 1:
            raise UserError(f"--image-size must be positive, got {self.image_size}")
        return self

    def _horizon_unit(self) -> str:
        if self.horizon_m is not None:
            return (f"metres: the target is the first frame at least {self.horizon_m:g} m of path after O_t "
                    f"(--horizon-m; --horizon unused)")
        if self.resample == "steps":
            return (f"keyframes: T = {self.horizon} keyframes, a new keyframe each time the agent has moved "
                    f">= {self.step_distance_m:g} m or turned >= {self.step_turn_deg:g} deg since the last one "
                    f"(--resample steps)")
        return f"frames: T = {self.horizon} recorded frames (one per discrete action step, as in the paper)"

    def as_dict(self) -> dict:
        return {
            "horizon": self.horizon,
            "min_mean_depth": self.min_mean_depth,
            "depth_range": list(self.depth_range),
            "max_dtheta_deg": self.max_dtheta_deg,
            "min_displacement_m": self.min_displacement_m,
            "image_size": None if self.image_size is None else list(self.image_size),
            "resize": self.resize,
            "horizon_unit": self._horizon_unit(),
            "resample": ({"mode": "steps", "step_distance_m": self.step_distance_m, "step_turn_deg": self.step_turn_deg}
                         if self.resample == "steps" else {"mode": "none"}),
            "horizon_m": self.horizon_m,
            "with_target_image": self.with_target_image,
            "filter_order": list(self.filter_order()),
            "dtheta_tolerance_rad": DTHETA_TOLERANCE_RAD,
            "target": {"names": ["dx", "dy", "dtheta"], "units": ["m", "m", "rad"],
                       "convention": "dx lateral + right, dy forward, dtheta heading change + left, "
                                     "in the frame of O_t (imaginenav_data.poses.relative_pose)"},
        }


def mean_normalised_depth(depth, depth_range=(0.5, 5.0)) -> np.ndarray:
    """Mean over each image of ``(clip(d, lo, hi) - lo) / (hi - lo)``; ``(T, H, W)`` → ``(T,)`` float64."""
    lo, hi = float(depth_range[0]), float(depth_range[1])
    d = np.asarray(depth, np.float32)
    if d.ndim == 2:
        d = d[None]
    d = np.clip(d, np.float32(lo), np.float32(hi))
    m = d.reshape(len(d), -1).mean(axis=1, dtype=np.float64)
    return (m - lo) / (hi - lo)


@dataclass
class PairSelection:
    frames: np.ndarray  # (K,) int64, t
    targets: np.ndarray  # (K, 3) float64
    mean_depth: np.ndarray  # (K,) float64
    counts: dict
    target_frames: np.ndarray | None = None  # (K,) int64, the frame of the target (t + T without resampling)


def keyframes(pose, step_distance_m: float = 0.25, step_turn_deg: float = 30.0) -> np.ndarray:
    """Indices of the keyframes of a trajectory: frame 0, then each frame at which the agent has
    moved >= ``step_distance_m`` (straight-line, from the last keyframe) or turned >=
    ``step_turn_deg`` (|wrapped yaw change|) since the last keyframe. A 1e-6 tolerance lets exact
    0.25 m / 30 deg steps of a discrete agent count despite float noise."""
    pose = np.asarray(pose, np.float64)
    n = len(pose)
    if n == 0:
        return np.zeros(0, np.int64)
    d2 = (float(step_distance_m) - 1e-6) ** 2
    turn = math.radians(step_turn_deg) - DTHETA_TOLERANCE_RAD
    out = [0]
    kx, ky, kyaw = pose[0]
    xs, ys, yaws = pose[:, 0].tolist(), pose[:, 1].tolist(), pose[:, 2].tolist()
    for i in range(1, n):
        dyaw = (yaws[i] - kyaw + math.pi) % (2 * math.pi) - math.pi
        if (xs[i] - kx) ** 2 + (ys[i] - ky) ** 2 >= d2 or abs(dyaw) >= turn:
            out.append(i)
            kx, ky, kyaw = xs[i], ys[i], yaws[i]
    return np.asarray(out, np.int64)


def pair_indices(pose, cfg: PairOptions) -> tuple[np.ndarray, np.ndarray, dict]:
    """(t, target frame, drop counts before the depth filter) under the config's horizon rule."""
    pose = np.asarray(pose, np.float64)
    n = len(pose)
    T = int(cfg.horizon)
    if cfg.horizon_m is not None:
        step = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1])) if n > 1 else np.zeros(0)
        cum = np.concatenate([[0.0], np.cumsum(step)])
        tgt = np.searchsorted(cum, cum + cfg.horizon_m - 1e-9, side="left")
        valid = np.nonzero(tgt < n)[0]
        return valid.astype(np.int64), tgt[valid].astype(np.int64), {"dropped_horizon": int(n - len(valid))}
    if cfg.resample == "steps":
        k = keyframes(pose, cfg.step_distance_m, cfg.step_turn_deg)
        m = max(len(k) - T, 0)
        return k[:m], k[T:T + m], {"dropped_resample": int(n - len(k)), "dropped_horizon": int(len(k) - m)}
    m = max(n - T, 0)
    t = np.arange(m)
    return t, t + T, {"dropped_horizon": n - m}


def select_pairs(pose, depth, cfg: PairOptions) -> PairSelection:
    """Apply the pair rule to one episode (``pose`` (n, 3), ``depth`` (n, H, W)).

    Only the depth of candidate frames is looked at (``t < n - T`` without resampling).
    """
    pose = np.asarray(pose, np.float64)
    n = len(pose)
    t, tgt, pre = pair_indices(pose, cfg)
    m = len(t)
    if m and cfg.resample == "none" and cfg.horizon_m is None:
        md = mean_normalised_depth(depth[:m], cfg.depth_range)  # contiguous: frames 0..m-1
    else:
        md = mean_normalised_depth(np.asarray(depth)[t], cfg.depth_range) if m else np.zeros(0)
    depth_ok = md >= cfg.min_mean_depth
    targets = relative_pose(pose[t], pose[tgt]) if m else np.zeros((0, 3))
    dtheta_ok = np.abs(targets[:, 2]) <= math.radians(cfg.max_dtheta_deg) + DTHETA_TOLERANCE_RAD
    disp_ok = np.hypot(targets[:, 0], targets[:, 1]) >= cfg.min_displacement_m
    keep = depth_ok & dtheta_ok & disp_ok
    counts = {"frames": n, **pre}
    counts.update({
        "dropped_depth": int((~depth_ok).sum()),
        "dropped_dtheta": int((depth_ok & ~dtheta_ok).sum()),
        "dropped_displacement": int((depth_ok & dtheta_ok & ~disp_ok).sum()),
        "kept": int(keep.sum()),
    })
    return PairSelection(t[keep], targets[keep], md[keep], counts, tgt[keep])
