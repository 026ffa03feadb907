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
and do not depend on ``-j``; the simulator's sensor noise takes its normals from windows of a block
drawn once per run seed (:class:`NormalPool`, for speed), the functions here also from a Generator
directly. :class:`NoiseOptions` is what a run records (``to_json``).
"""

from __future__ import annotations

import contextvars
import dataclasses
import hashlib
import math
import threading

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
POOL_SIZE = 1 << 21  # standard normals in a NormalPool (8 MiB of float32)


class NormalPool:
    """A fixed block of standard normals, from a seed alone, that per-frame noise takes random windows of.

    Drawing fresh normals for every pixel of every frame costs more than rendering the frame, so the
    simulator draws ``POOL_SIZE`` of them once per seed (the run's: the same block in every worker)
    and each frame's noise is a window of it at an offset the EPISODE's stream picks (so a run still
    reproduces byte for byte and does not depend on ``-j``). Every frame's noise is exactly Gaussian
    and each pixel's is independent across frames whose windows differ; two windows that overlap hold
    the same values shifted by their offsets' difference (for a 128x128 RGB frame, about one frame pair
    in 20). Derived tables (the values scaled, rounded, split by sign) are cached per scale."""

    def __init__(self, seed: int, size: int = POOL_SIZE):
        ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x9001])
        self.values = np.random.default_rng(ss).standard_normal(int(size), dtype=np.float32)
        self._derived: dict = {}

    def __len__(self) -> int:
        return len(self.values)

    def cached(self, key, make, *args):
        """``make(values, *args)``, computed once per key."""
        got = self._derived.get(key)
        if got is None:
            got = self._derived[key] = make(self.values, *args)
        return got


def _rounded_table(values: np.ndarray, scale: float) -> np.ndarray:
    v = np.rint(values * np.float32(scale))
    np.clip(v, -32768, 32767, out=v)
    return v.astype(np.int16)


def _jitter_entries(dr: np.ndarray, dc: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """For row and column shifts of the pixels of consecutive frames of ``shape`` ((H, W) or (V, H, W)):
    the shifted pixels' flat indices and the (clamped) flat indices they read, both intp (numpy's index
    type: a gather with them needs no conversion)."""
    h, w = shape[-2:]
    hw = h * w
    pos = np.flatnonzero((dr != 0) | (dc != 0)).astype(np.int64)
    view, rc = np.divmod(pos, hw)
    r, c = np.divmod(rc, w)
    r = np.clip(r + dr[pos], 0, h - 1)
    c = np.clip(c + dc[pos], 0, w - 1)
    return pos.astype(np.intp), (view * hw + r * w + c).astype(np.intp)


def _jitter_frames(values: np.ndarray, scale: float, shape):
    """Jitter patterns for frame-aligned windows of the pool: row shifts ``rint(scale * values[i])``,
    column shifts from the pool's other half; per frame k the entries ``bounds[k]:bounds[k + 1]`` of
    (shifted pixel, pixel it reads), local to the frame."""
    n = int(np.prod(shape))
    dr = _rounded_table(values, scale)
    dc = np.roll(dr, -(len(values) // 2))
    frames = len(values) // n
    dr, dc = dr[:frames * n], dc[:frames * n]
    pos, src = _jitter_entries(dr.reshape(-1, n).reshape(-1), dc, (frames * int(np.prod(shape[:-2], dtype=np.int64)),)
                               + tuple(shape[-2:]))
    bounds = np.searchsorted(pos, np.arange(frames + 1, dtype=np.int64) * n)
    frame_of = np.repeat(np.arange(frames, dtype=np.int64), np.diff(bounds))
    return bounds.tolist(), (pos - frame_of * n).astype(np.intp), (src - frame_of * n).astype(np.intp)


def _saturating_table(values: np.ndarray, scale: float):
    """``rint(values * scale)`` split into uint8 positive and negative parts."""
    v = np.clip(_rounded_table(values, scale), -255, 255)
    return np.maximum(v, 0).astype(np.uint8), np.maximum(-v, 0).astype(np.uint8)


class NormalSource:
    """Standard normals for one frame's noise: fresh from ``rng``, or windows of a :class:`NormalPool`
    at offsets ``rng`` picks (when the frame is not larger than half the pool). What a frame shape and
    scale need from the pool is looked up once per source (``_plans``), and :func:`redwood_depth` keeps
    its work arrays here between frames."""

    def __init__(self, rng: np.random.Generator, pool: NormalPool | None = None):
        self.rng = rng
        self.pool = pool
        self._plans: dict = {}

    def _pooled(self, n: int) -> bool:
        return self.pool is not None and n <= len(self.pool) // 2

    def offset(self, n: int) -> int | None:
        """A window's offset into the pool, or None: draw fresh normals."""
        if not self._pooled(n):
            return None
        return min(int(self.rng.random() * (len(self.pool) - n + 1)), len(self.pool) - n)

    def _window(self, kind, n: int, scale: float, make):
        """The pool's table ``make`` of ``scale`` (cached) and a window's offset for n samples; None: fresh."""
        key = (kind, n, scale)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = ((self.pool.cached((kind, scale), make, np.float32(scale)
                                                         if kind == "scaled" else scale), len(self.pool) - n)
                                       if self._pooled(n) else None)
        if plan is None:
            return None, None
        table, last = plan
        return table, min(int(self.rng.random() * (last + 1)), last)  # = offset(n)

    def normals(self, shape, scale: float = 1.0) -> np.ndarray:
        """float32 normals of σ ``scale`` (read-only when pooled)."""
        return self.flat_normals(math.prod(shape), scale).reshape(shape)

    def flat_normals(self, n: int, scale: float = 1.0) -> np.ndarray:
        """:meth:`normals` of shape (n,)."""
        table, off = self._window("scaled", n, scale, np.multiply)
        if table is None:
            z = self.rng.standard_normal(n, dtype=np.float32)
            if scale != 1.0:
                z *= np.float32(scale)
            return z
        return table[off:off + n]

    def jitter(self, shape, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """Pixel jitter of ``rint(N(0, scale²))`` rows and columns for one frame of ``shape`` ((H, W) or
        (V, H, W)), as (flat indices of the shifted pixels, flat indices they read, clamped to their view).
        Pooled: one of the pool's frame-aligned patterns (``len(pool) // pixels`` of them)."""
        key = ("jitter", shape, scale)
        plan = self._plans.get(key)
        if plan is None:
            n = math.prod(shape)
            plan = None
            if self._pooled(n):
                bounds, pos, src = self.pool.cached(("jitter", scale, shape), _jitter_frames, scale, shape)
                plan = (bounds, pos, src, len(bounds) - 2)
            self._plans[key] = plan
        if plan is None:
            n = math.prod(shape)
            z = self.rng.standard_normal(2 * n, dtype=np.float32)
            return _jitter_entries(_rounded_table(z[:n], scale), _rounded_table(z[n:], scale), shape)
        bounds, pos, src, last = plan
        k = min(int(self.rng.random() * (last + 1)), last)
        a, b = bounds[k], bounds[k + 1]
        return pos[a:b], src[a:b]

    def saturating(self, n: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """``rint(N(0, scale²))`` over n samples as uint8 (positive part, negative part)."""
        t, off = self._window("saturating", n, scale, _saturating_table)
        if t is None:
            return _saturating_table(self.rng.standard_normal(n, dtype=np.float32), scale)
        return t[0][off:off + n], t[1][off:off + n]

    def depth_frame(self, shape, jitter_px: float, sigma: float):
        """:func:`redwood_depth`'s draws for one frame of ``shape``: its jitter (shifted pixels, the pixels
        they read, flat) then its normals of σ ``sigma`` (flat), exactly as :meth:`jitter` then
        :meth:`flat_normals` (pooled: with one lookup)."""
        key = ("depth", shape, jitter_px, sigma)
        plan = self._plans.get(key)
        if plan is None:
            n = math.prod(shape)
            plan = False
            if self._pooled(n):
                bounds, pos, at, table = self._depth_tables(shape, jitter_px, sigma)
                plan = (bounds, pos, at, len(bounds) - 2, table, len(self.pool) - n, n)
            self._plans[key] = plan
        if plan is False:
            pos, at = self.jitter(shape, jitter_px)
            return pos, at, self.flat_normals(math.prod(shape), sigma)
        bounds, pos, at, last, table, last_off, n = plan
        rand = self.rng.random
        j = min(int(rand() * (last + 1)), last)
        off = min(int(rand() * (last_off + 1)), last_off)
        a, b = bounds[j], bounds[j + 1]
        return pos[a:b], at[a:b], table[off:off + n]

    def _depth_tables(self, shape, jitter_px: float, sigma: float):
        """The pool's tables for redwood-like depth of frames of ``shape``: the frame-aligned jitter patterns
        (bounds, shifted pixels, pixels they read) and the normals scaled by ``sigma``."""
        bounds, pos, at = self.pool.cached(("jitter", jitter_px, shape), _jitter_frames, jitter_px, shape)
        return bounds, pos, at, self.pool.cached(("scaled", sigma), np.multiply, np.float32(sigma))

    def work(self, shape):
        """:func:`redwood_depth`'s work arrays for frames of ``shape`` (never returned): float32 flat, the
        same as ``shape``, and two bool of ``shape``."""
        key = ("work", shape)
        w = self._plans.get(key)
        if w is None:
            k = np.empty(math.prod(shape), np.float32)
            w = self._plans[key] = (k, k.reshape(shape), np.empty(shape, bool), np.empty(shape, bool))
        return w


def _source(rng) -> NormalSource:
    return rng if isinstance(rng, NormalSource) else NormalSource(rng)


def jitter_gather(img: np.ndarray, source, sigma_px: float, out: np.ndarray | None = None) -> np.ndarray:
    """Each pixel of ``img`` (H, W) or (V, H, W) read from a pixel shifted by ``rint(N(0, sigma_px²))``
    rows and columns, clamped to its view; only the shifted pixels are touched (at 0.25 px, 9 %).
    ``out``: write into this array (it may be ``img`` itself) instead of a copy."""
    d = np.asarray(img)
    pos, src = _source(source).jitter(d.shape, sigma_px)
    if out is None:
        out = d.copy()
    if len(pos):
        out.reshape(-1)[pos] = d.reshape(-1)[src]  # the right side is gathered first: in place is safe
    return out


_REDWOOD_C = np.float32(REDWOOD_BASELINE / REDWOOD_QUANTUM)
_FAR_LIMITS: dict = {}


def _far_limits(far):
    """For :func:`redwood_depth`'s ``far``: the jittered clean disparity (in 1/8 steps) a reading must
    exceed (None: no far clip), and the largest kept result as float32 bits (None: none is kept)."""
    got = _FAR_LIMITS.get(far)
    if got is None:
        c = _REDWOOD_C
        bound = np.array(np.finfo(np.float32).max, np.float32).view(np.uint32)  # k > 0: a finite result
        thr = None
        if far is not None:
            thr = c / (np.float32(far) - np.float32(1e-4))
            f = np.float32(far) + np.float32(0.0)  # (-0 as +0)
            bound = np.minimum(np.array(f).view(np.uint32), bound) if f >= 0 else None  # far < 0: nothing kept
        got = (thr, bound)
        if len(_FAR_LIMITS) < 64:
            _FAR_LIMITS[far] = got
    return got


def _quiet_context():
    """This thread's copy of a context in which numpy ignores divide, invalid and overflow errors, as in
    ``np.errstate(divide="ignore", invalid="ignore", over="ignore")``, or None. numpy (2.x) keeps its error
    state in a context variable, so a context copied once under that errstate and run per frame does the
    same as entering one per frame (which costs more than a numpy pass); checked when it is made."""
    ctx = getattr(_QUIET, "ctx", None)
    if ctx is None:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ctx = contextvars.copy_context()
        errs = ctx.run(np.geterr)
        if not all(errs[k] == "ignore" for k in ("divide", "invalid", "over")):
            ctx = False  # an error state outside the context: np.errstate per frame
        _QUIET.ctx = ctx
    return ctx or None


_QUIET = threading.local()


def redwood_depth(depth, rng, multiplier: float = 1.0, far: float | None = None, *,
                  overwrite: bool = False) -> np.ndarray:
    """Redwood-like noisy copy of a depth image (H, W) or a stack (V, H, W) in metres (see the module
    docstring); 0 where the reading is dropped. ``rng``: a Generator (fresh normals) or a
    :class:`NormalSource`. ``far``: the sensor's far limit (a clean reading at it, the far clip, and a
    noisy one beyond it are dropped); None: only non-positive and non-finite readings are.
    ``overwrite``: the result may be written over ``depth`` (an array the caller gives up)."""
    src = _source(rng)
    d = np.asarray(depth, np.float32)
    ctx = _quiet_context()
    if ctx is None:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return _redwood(d, src, float(multiplier), far, overwrite)
    return ctx.run(_redwood, d, src, float(multiplier), far, overwrite)


def _redwood(d: np.ndarray, src: NormalSource, m: float, far, overwrite: bool) -> np.ndarray:
    shape = d.shape
    kf, k, seen, valid = src.work(shape)
    thr, bound = _far_limits(far)
    if overwrite and d.flags.c_contiguous and d.flags.writeable:
        out = d
    else:
        out = np.empty(shape, np.uint32).view(np.float32)
    pos = at = z = None
    if m > 0:
        pos, at, z = src.depth_frame(shape, *_redwood_sigmas(m))
    _redwood_arithmetic(d, out, k, kf, seen, valid, pos, at, z, thr, bound)
    return out


def _redwood_sigmas(m: float) -> tuple[float, float]:
    """The pixel jitter's σ (px) and the disparity noise's σ in 1/8 steps for a multiplier ``m``."""
    return REDWOOD_JITTER_PX * m, REDWOOD_DISPARITY_SIGMA * m / REDWOOD_QUANTUM


def _redwood_arithmetic(d, out, k, kf, seen, valid, pos, at, z, thr, bound) -> None:
    """The redwood-like depth of ``d`` into ``out`` (it may be ``d``): k, kf, seen, valid are work arrays
    (k of d's shape, kf its flat view); ``pos``, ``at``, ``z``: the frame's jitter and normals (None: a
    multiplier of 0); ``thr``, ``bound``: :func:`_far_limits`. Floating-point errors are ignored by the caller.

    k = rint((35.130 / d + N(0, sigma²)) * 8): the disparity in 1/8 steps; back to depth 35.130 / (k / 8).
    A reading is kept where k > 0 and 35.130 / (k / 8) is finite and within ``far`` (and, with ``far``, its
    clean jittered reading was not at the far clip). For k > 0 (whole or +inf), 35.130 / (k / 8) is +0
    (k = inf: d = 0) or positive, and every other k (0, negative, NaN) gives -0, a negative, +-inf or NaN: so
    the test is one unsigned comparison of the result's bits, 0 <= bits <= bits(far) (floats >= +0 sort as
    their bits, and the sign bit puts negatives above them), and the dropped readings are zeroed as bits.
    One numpy call per step into the work arrays: this runs on every frame."""
    c = _REDWOOD_C
    np.divide(c, d, out=k)  # (the only read of d: the result may go into it)
    if pos is not None:  # the jitter moves the clean readings (as disparities: the same gather) before the noise
        kf[pos] = kf[at]  # the right side is gathered first: in place is safe
    if thr is not None:  # a clean reading at the far clip: nothing within range, dropped
        np.greater(k, thr, out=seen)
    if z is not None:
        np.add(kf, z, out=kf)
    np.rint(k, out=k)
    np.divide(c, k, out=out)
    bits = out.view(np.uint32)
    if bound is None:
        bits.fill(0)
    else:
        np.less_equal(bits, bound, out=valid)
        if thr is not None:
            np.logical_and(valid, seen, out=valid)
        np.multiply(bits, valid, out=bits)


def _saturating_add(x: np.ndarray, pos: np.ndarray, neg: np.ndarray, out=None, work=None) -> np.ndarray:
    """``x`` (uint8, flat) plus ``pos`` then minus ``neg`` (uint8 of x's size), saturating at 0 and 255:
    ``min(x, 255 - pos) + pos``, then ``max(., neg) - neg``; 255 - pos is ~pos (into ``work``, if given)."""
    out = np.minimum(x, np.invert(pos, out=work), out=out)
    out += pos
    np.maximum(out, neg, out=out)
    out -= neg
    return out


def gaussian_rgb(rgb, rng, intensity: float, *, overwrite: bool = False) -> np.ndarray:
    """uint8 image (..., 3) plus Gaussian noise of σ = ``intensity`` on the 0-1 scale, clipped, rounded
    (``rint(x + n) = x + rint(n)`` for integer x, so the noise is rounded to whole levels first and
    added with saturation: :func:`_saturating_add`). ``overwrite``: the result may be written over ``rgb``
    (an array the caller gives up)."""
    x = np.asarray(rgb, np.uint8)
    if intensity <= 0:
        return x.copy()
    pos, neg = _source(rng).saturating(x.size, 255.0 * intensity)
    xf = x.reshape(-1)
    return _saturating_add(xf, pos, neg, out=xf if overwrite and x.flags.c_contiguous and x.flags.writeable
                           else None).reshape(x.shape)


def _camera_plan(src: NormalSource, depth: np.ndarray, rgb: np.ndarray, noise: "NoiseOptions", far):
    """What :func:`_camera_in_place` needs for these maps' shapes, or False: the general path applies (a map
    too large for the pool, a multiplier or intensity of 0, a far limit that keeps nothing)."""
    m, sigma = float(noise.depth_multiplier), float(noise.rgb)
    shape, n, n_rgb = depth.shape, depth.size, rgb.size
    thr, bound = _far_limits(far)
    if not (m > 0 and sigma > 0 and bound is not None and src._pooled(n) and src._pooled(n_rgb)):
        return False
    pool = src.pool
    bounds, pos, at, z = src._depth_tables(shape, *_redwood_sigmas(m))
    plus, minus = pool.cached(("saturating", 255.0 * sigma), _saturating_table, 255.0 * sigma)
    kf, k, seen, valid = src.work(shape)
    return (n, n_rgb, bounds, pos, at, len(bounds) - 1, z, len(pool) - n + 1, plus, minus, len(pool) - n_rgb + 1,
            np.empty(n_rgb, np.uint8), kf, k, seen, valid, thr, bound)


def _camera_in_place(views: dict, noise: "NoiseOptions", src: NormalSource, far) -> bool:
    """:func:`sensor_noise` of redwood-like depth and Gaussian RGB written over the maps, bit for bit as
    :func:`redwood_depth` then :func:`gaussian_rgb` with the same draws in the same order (the jitter
    frame, the depth window, the RGB window: one call for the three uniforms) and every table looked up
    once per shape. False: nothing was done (the general path applies)."""
    d, x = views.get("depth"), views.get("rgb")
    if (noise.depth != "redwood-like" or d is None or x is None or d.dtype != np.float32 or x.dtype != np.uint8
            or not (d.flags.c_contiguous and d.flags.writeable and x.flags.c_contiguous and x.flags.writeable)):
        return False
    key = ("camera", d.shape, x.size, noise.depth_multiplier, noise.rgb, far)
    plan = src._plans.get(key)
    if plan is None:
        plan = src._plans[key] = _camera_plan(src, d, x, noise, far)
    if plan is False:
        return False
    n, n_rgb, bounds, pos, at, frames, z, offsets, plus, minus, rgb_offsets, work, kf, k, seen, valid, thr, bound = plan
    u = src.rng.random(3).tolist()  # = three rng.random() calls, as NormalSource.depth_frame then saturating
    j = min(int(u[0] * frames), frames - 1)
    off = min(int(u[1] * offsets), offsets - 1)
    r = min(int(u[2] * rgb_offsets), rgb_offsets - 1)
    a, b = bounds[j], bounds[j + 1]
    args = (d, d, k, kf, seen, valid, pos[a:b], at[a:b], z[off:off + n], thr, bound)
    ctx = _quiet_context()  # (this thread's)
    if ctx is None:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            _redwood_arithmetic(*args)
    else:
        ctx.run(_redwood_arithmetic, *args)
    xf = x.reshape(-1)
    _saturating_add(xf, plus[r:r + n_rgb], minus[r:r + n_rgb], out=xf, work=work)
    return True


def sensor_noise(views: dict, noise: "NoiseOptions", rng, far: float, overwrite: bool = False) -> dict:
    """``noise``'s camera noise on rendered maps (a single view or panorama stacks), depth first, then RGB
    (the order the draws come from ``rng``); maps other than depth and RGB pass unchanged. ``overwrite``:
    the noisy maps may be written over the clean ones (the caller's fresh renders, nobody else's)."""
    if overwrite and isinstance(rng, NormalSource) and _camera_in_place(views, noise, rng, far):
        return views
    if noise.depth != "none" and "depth" in views:
        views["depth"] = redwood_depth(views["depth"], rng, noise.depth_multiplier, far=far, overwrite=overwrite)
    if noise.rgb > 0 and "rgb" in views:
        views["rgb"] = gaussian_rgb(views["rgb"], rng, noise.rgb, overwrite=overwrite)
    return views


# ------------------------------------------------------------------------------------------ actuation
def locobot_params(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(mean, σ) of (forward m, lateral m, rotation rad) for a ``move`` or a ``turn``."""
    t = LOCOBOT[kind]
    return np.asarray(t["mean"], np.float64), np.sqrt(np.asarray(t["variance"], np.float64))


_LOCOBOT = {k: locobot_params(k) for k in LOCOBOT}
_LOCOBOT_FLOATS = {k: (m.tolist(), sd.tolist()) for k, (m, sd) in _LOCOBOT.items()}


def actuation_error(rng: np.random.Generator, kind: str, multiplier: float) -> np.ndarray:
    """One action's (forward, lateral, rotation) error: a truncated Gaussian sample of the LoCoBot
    table of ``kind`` (``move`` / ``turn``) times ``multiplier`` (the rotation's sign still to apply)."""
    mean, std = _LOCOBOT_FLOATS[kind]
    z = rng.standard_normal(3).tolist()
    bad = [i for i in range(3) if abs(z[i]) > TRUNCATION_SIGMAS]
    while bad:  # a normal truncated at ±3 σ: the samples beyond are redrawn (in index order)
        for i, v in zip(bad, rng.standard_normal(len(bad)).tolist()):
            z[i] = v
        bad = [i for i in range(3) if abs(z[i]) > TRUNCATION_SIGMAS]
    m = float(multiplier)
    return np.array([(z[i] * std[i] + mean[i]) * m for i in range(3)])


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
