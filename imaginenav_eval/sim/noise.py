"""Sensor, actuation and odometry noise of the simulator (pure numpy; issue #20).

The models (each written from its description, numbers from Habitat for reference):

* **depth ``redwood-like``**: a depth value is read from a jittered pixel (Gaussian shift of
  σ = 0.25 px × multiplier on each axis, rounded to the nearest pixel, kept inside the image), turned
  into a disparity ``35.130 / d``, given Gaussian noise of σ = 0.027778 × multiplier, quantised to
  1/8 and turned back into a depth. Readings at or beyond the sensor's far limit (the clean depth's
  far clip, or a noisy depth past it) are dropped: 0, the value the agent treats as invalid. No
  distortion table.
* **RGB ``gaussian``**: additive Gaussian noise of σ = intensity on the 0–1 scale (Habitat's
  GaussianNoiseModel uses 0.1–0.2), clipped to [0, 1], back to uint8 (rounded).
* **actuation ``locobot``**: every action's (forward, lateral, rotation) error is a truncated
  Gaussian (±3 σ about its mean) times the multiplier; the parameters are habitat-sim's LoCoBot ILQR
  tables of ``pyrobot_noisy_controls`` (its default controller), one for moves and one for turns.
  habitat-sim passes each table's second list as a diagonal covariance, so σ = √value (that is what
  its samples have; we do the same). Forward errors add to the commanded 0.25 m, lateral errors move
  the agent to its right, rotation errors turn it left; a turn's rotation error has the turn's sign
  (both directions overshoot on average, as in habitat-sim). ``sliding=False`` (Habitat's 2020
  PointNav challenge): a move that would collide does not slide along the wall, the agent stays put.
* **odometry** (what GPS+compass report): ``true``; ``dead-reckoning`` integrates the commanded
  actions (0.25 m forward, 30° turns, collisions not sensed) from the start pose, so it drifts by
  exactly the actuation errors; ``drift`` is the true pose plus a random walk whose position and
  heading steps have σ_pos·√(metres moved) and σ_yaw·√(radians turned) (σ after one metre / radian).

Every random stream is seeded per episode (:func:`episode_streams`) so runs reproduce byte for byte
and do not depend on ``-j``. :class:`NoiseOptions` is what a run records (``to_json``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np

DEPTH_MODELS = ("none", "redwood-like")
ACTUATION_MODELS = ("none", "locobot")
ODOMETRY_MODES = ("true", "dead-reckoning", "drift")

# redwood-like depth: disparity = REDWOOD_BASELINE / depth (habitat-sim's 35.130), σ and quantum
REDWOOD_BASELINE = 35.130
REDWOOD_DISPARITY_SIGMA = 0.027778
REDWOOD_QUANTUM = 1.0 / 8.0
REDWOOD_JITTER_PX = 0.25

# habitat-sim pyrobot_noisy_controls, LoCoBot, ILQR: (mean, variance) of (forward m, lateral m, rotation rad)
LOCOBOT = {
    "move": {"mean": (0.014, 0.009, 0.008), "variance": (0.006, 0.005, 0.004)},
    "turn": {"mean": (0.003, 0.003, 0.023), "variance": (0.002, 0.003, 0.012)},
}
TRUNCATION_SIGMAS = 3.0


@dataclasses.dataclass(frozen=True)
class NoiseOptions:
    """The simulator's noise settings (``none`` everywhere by default: today's noise-free simulator)."""

    preset: str = "none"  # the preset these settings started from ("custom" once an option overrides it)
    depth: str = "none"  # none | redwood-like
    depth_multiplier: float = 1.0
    rgb: float = 0.0  # Gaussian σ on the 0-1 scale; 0: off
    actuation: str = "none"  # none | locobot
    actuation_multiplier: float = 1.0
    sliding: bool = True
    odometry: str = "true"  # true | dead-reckoning | drift
    odometry_sigma: tuple[float, float] = (0.05, 0.05)  # drift: σ metres per √metre, σ radians per √radian

    @property
    def is_none(self) -> bool:
        """No noise of any kind (the simulator behaves exactly as without noise options)."""
        return (self.depth == "none" and self.rgb == 0 and self.actuation == "none" and self.sliding
                and self.odometry == "true")

    @property
    def sensors(self) -> bool:
        return self.depth != "none" or self.rgb > 0

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["odometry_sigma"] = [float(v) for v in self.odometry_sigma]
        return d

    @classmethod
    def from_json(cls, d) -> NoiseOptions:
        if not d:
            return cls()
        fields = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in dict(d).items() if k in fields}
        if "odometry_sigma" in kw:
            kw["odometry_sigma"] = tuple(float(v) for v in kw["odometry_sigma"])
        return cls(**kw)

    def label(self) -> str:
        """One line for summaries and result rows: ``none``, or the preset and every part that is on."""
        if self.is_none:
            return "none"
        parts = []
        if self.depth != "none":
            parts.append(f"depth {self.depth} x{self.depth_multiplier:g}")
        if self.rgb > 0:
            parts.append(f"rgb gaussian {self.rgb:g}")
        if self.actuation != "none":
            parts.append(f"actuation {self.actuation} x{self.actuation_multiplier:g}")
        if not self.sliding:
            parts.append("no sliding")
        if self.odometry != "true":
            sig = (f" {self.odometry_sigma[0]:g} m/sqrt(m), {self.odometry_sigma[1]:g} rad/sqrt(rad)"
                   if self.odometry == "drift" else "")
            parts.append(f"odometry {self.odometry}{sig}")
        return f"{self.preset}: " + ", ".join(parts)

    def validate(self) -> None:
        """One-line :class:`~imaginenav_data.errors.UserError` naming the option at fault."""
        from imaginenav_data.errors import UserError

        if self.depth not in DEPTH_MODELS:
            raise UserError(f"--depth-noise {self.depth!r}: choose {', '.join(DEPTH_MODELS)}")
        if self.actuation not in ACTUATION_MODELS:
            raise UserError(f"--actuation-noise {self.actuation!r}: choose {', '.join(ACTUATION_MODELS)}")
        if self.odometry not in ODOMETRY_MODES:
            raise UserError(f"--odometry {self.odometry!r}: choose {', '.join(ODOMETRY_MODES)}")
        for opt, v in (("--depth-noise-multiplier", self.depth_multiplier), ("--rgb-noise", self.rgb),
                       ("--actuation-noise-multiplier", self.actuation_multiplier)):
            if not (math.isfinite(v) and v >= 0):
                raise UserError(f"{opt} {v:g}: must be a non-negative number")
        if self.rgb > 1:
            raise UserError(f"--rgb-noise {self.rgb:g}: a standard deviation on the 0-1 scale (Habitat uses 0.1-0.2)")
        if len(self.odometry_sigma) != 2 or not all(math.isfinite(v) and v >= 0 for v in self.odometry_sigma):
            raise UserError(f"--odometry-sigma {','.join(f'{v:g}' for v in self.odometry_sigma)}: two non-negative "
                            "numbers POS,YAW (metres per sqrt(metre), radians per sqrt(radian))")


PRESETS = {
    "none": NoiseOptions(),
    # close to Habitat's 2020 PointNav challenge (which also dropped GPS+compass: see --odometry)
    "pointnav-2020": NoiseOptions(preset="pointnav-2020", depth="redwood-like", depth_multiplier=1.0, rgb=0.1,
                                  actuation="locobot", actuation_multiplier=0.5, sliding=False),
}


def parse_sigma(text: str) -> tuple[float, float]:
    """``--odometry-sigma POS[,YAW]`` (one number: both)."""
    from imaginenav_data.errors import UserError

    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        vals = []
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2:
        raise UserError(f"--odometry-sigma {text!r}: expected POS,YAW (e.g. 0.05,0.05) or one number for both")
    if not all(math.isfinite(v) and v >= 0 for v in vals):
        raise UserError(f"--odometry-sigma {text}: must be non-negative numbers")
    return (vals[0], vals[1])


def noise_options(preset: str = "none", *, depth=None, depth_multiplier=None, rgb=None, actuation=None,
                  actuation_multiplier=None, sliding=None, odometry=None, odometry_sigma=None,
                  preset_option: str = "--noise") -> NoiseOptions:
    """The preset with the given overrides (None: the preset's), validated; overriding a part of a
    preset other than ``none`` names the result ``PRESET+custom``."""
    from imaginenav_data.errors import UserError

    if preset not in PRESETS:
        raise UserError(f"{preset_option} {preset!r}: choose {', '.join(PRESETS)}")
    base = PRESETS[preset]
    kw = {k: v for k, v in dict(depth=depth, depth_multiplier=depth_multiplier, rgb=rgb, actuation=actuation,
                                actuation_multiplier=actuation_multiplier, sliding=sliding, odometry=odometry).items()
          if v is not None}
    if odometry_sigma is not None:
        kw["odometry_sigma"] = (parse_sigma(odometry_sigma) if isinstance(odometry_sigma, str)
                                else tuple(float(v) for v in odometry_sigma))
    opts = dataclasses.replace(base, **kw)
    if odometry_sigma is not None and opts.odometry != "drift":
        raise UserError(f"--odometry-sigma {odometry_sigma}: the drift's size, an option of --odometry drift "
                        f"(--odometry is {opts.odometry})")
    if opts != base:
        opts = dataclasses.replace(opts, preset="custom" if preset == "none" else f"{preset}+custom")
    opts.validate()
    if opts.is_none:
        opts = PRESETS["none"]
    return opts


# ------------------------------------------------------------------------------------------ seeding
def _word(text: str) -> int:
    return int.from_bytes(hashlib.sha256(str(text).encode()).digest()[:4], "little")


def episode_streams(run_seed: int, scene_id: str, episode_id: str) -> dict[str, np.random.Generator]:
    """Independent generators for ``sensors``, ``actuation`` and ``odometry`` of one episode, from the
    run's seed and the episode's identity (so turning one part on does not change another's noise)."""
    ss = np.random.SeedSequence([int(run_seed) & 0xFFFFFFFF, _word(scene_id), _word(episode_id), 0x5E9015E])
    a, b, c = ss.spawn(3)
    return {"sensors": np.random.default_rng(a), "actuation": np.random.default_rng(b),
            "odometry": np.random.default_rng(c)}


# ------------------------------------------------------------------------------------------ sensors
def redwood_depth(depth, rng: np.random.Generator, multiplier: float = 1.0, far: float | None = None) -> np.ndarray:
    """Redwood-like noisy copy of a depth image (H, W) or a stack (..., H, W) in metres (see the
    module docstring); 0 where the reading is dropped. ``far``: the sensor's far limit (default: the
    image's largest value is not treated specially, only non-positive and non-finite readings)."""
    d = np.asarray(depth, np.float32)
    h, w = d.shape[-2:]
    m = float(multiplier)
    if m > 0:
        sig = np.float32(REDWOOD_JITTER_PX * m)
        jr = rng.standard_normal(d.shape, dtype=np.float32)
        jc = rng.standard_normal(d.shape, dtype=np.float32)
        rows = np.rint(jr * sig + np.arange(h, dtype=np.float32)[:, None])
        cols = np.rint(jc * sig + np.arange(w, dtype=np.float32)[None, :])
        np.clip(rows, 0, h - 1, out=rows)
        np.clip(cols, 0, w - 1, out=cols)
        flat = (rows.astype(np.intp) * w + cols.astype(np.intp))
        lead = d.reshape(-1, h * w)
        offs = (np.arange(lead.shape[0], dtype=np.intp) * (h * w)).reshape((-1,) + (1,) * 2)
        src = lead.ravel()[flat.reshape(-1, h, w) + offs].reshape(d.shape)
    else:
        src = d
    valid = np.isfinite(src) & (src > 0)
    if far is not None:
        valid &= src < np.float32(far) - np.float32(1e-4)
    disp = np.float32(REDWOOD_BASELINE) / np.where(valid, src, np.float32(1.0))
    if m > 0:
        disp += rng.standard_normal(d.shape, dtype=np.float32) * np.float32(REDWOOD_DISPARITY_SIGMA * m)
    q = np.rint(disp * np.float32(1.0 / REDWOOD_QUANTUM)) * np.float32(REDWOOD_QUANTUM)
    valid &= q > 0
    out = np.float32(REDWOOD_BASELINE) / np.where(valid, q, np.float32(1.0))
    if far is not None:
        valid &= out <= np.float32(far)
    out[~valid] = 0.0
    return out.astype(np.float32, copy=False)


def gaussian_rgb(rgb, rng: np.random.Generator, intensity: float) -> np.ndarray:
    """uint8 image (..., 3) plus Gaussian noise of σ = ``intensity`` on the 0-1 scale, clipped, rounded."""
    x = np.asarray(rgb)
    if intensity <= 0:
        return x.copy()
    n = rng.standard_normal(x.shape, dtype=np.float32)
    n *= np.float32(255.0 * intensity)
    n += x
    np.clip(n, 0.0, 255.0, out=n)
    return np.rint(n).astype(np.uint8)


# ------------------------------------------------------------------------------------------ actuation
def truncated_normal(rng: np.random.Generator, mean, std, n: int | None = None,
                     sigmas: float = TRUNCATION_SIGMAS) -> np.ndarray:
    """Samples of N(mean, std²) kept within ``mean ± sigmas·std`` (by redrawing), vectorised over the
    components of ``mean``; shape ``(len(mean),)`` or ``(n, len(mean))``."""
    mean = np.asarray(mean, np.float64)
    std = np.asarray(std, np.float64)
    shape = mean.shape if n is None else (int(n),) + mean.shape
    z = rng.standard_normal(shape)
    bad = np.abs(z) > sigmas
    while bad.any():
        z[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(z) > sigmas
    return mean + std * z


def locobot_params(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(mean, σ) of (forward m, lateral m, rotation rad) for a ``move`` or a ``turn``."""
    t = LOCOBOT[kind]
    return np.asarray(t["mean"], np.float64), np.sqrt(np.asarray(t["variance"], np.float64))


def actuation_error(rng: np.random.Generator, kind: str, multiplier: float) -> np.ndarray:
    """One action's (forward, lateral, rotation) error: a truncated Gaussian sample of the LoCoBot
    table of ``kind`` (``move`` / ``turn``) times ``multiplier`` (the rotation's sign still to apply)."""
    mean, std = locobot_params(kind)
    return float(multiplier) * truncated_normal(rng, mean, std)


# ------------------------------------------------------------------------------------------ odometry
class Odometry:
    """What GPS+compass report, as a floor-frame pose (the env turns it into gps/compass)."""

    def __init__(self, mode: str, sigma=(0.0, 0.0), rng: np.random.Generator | None = None):
        self.mode = mode
        self.sigma = (float(sigma[0]), float(sigma[1]))
        self.rng = rng
        self.pose = None
        self.drift = np.zeros(3)

    def reset(self, start_pose) -> None:
        self.pose = np.asarray(start_pose, np.float64).copy()
        self.drift = np.zeros(3)

    def update(self, commanded: tuple[float, float], true_pose, moved: float, turned: float) -> None:
        """After a step: ``commanded`` (forward metres, left-turn radians) as the action meant it,
        the true pose reached, the metres really moved and radians really turned."""
        from imaginenav_data.poses import compose_pose, wrap_angle

        if self.mode == "dead-reckoning":
            fwd, rot = commanded
            if fwd or rot:
                p = compose_pose(self.pose, np.array([0.0, fwd, 0.0]))
                self.pose = np.array([p[0], p[1], wrap_angle(p[2] + rot)])
            return
        if self.mode == "drift":
            sp, sy = self.sigma
            step = np.zeros(3)
            if moved > 0 and sp > 0:
                step[:2] = self.rng.standard_normal(2) * (sp * math.sqrt(moved))
            if turned > 0 and sy > 0:
                step[2] = self.rng.standard_normal() * (sy * math.sqrt(turned))
            self.drift = self.drift + step
        t = np.asarray(true_pose, np.float64)
        self.pose = np.array([t[0] + self.drift[0], t[1] + self.drift[1], wrap_angle(t[2] + self.drift[2])])
