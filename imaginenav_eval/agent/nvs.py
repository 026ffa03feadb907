"""Novel-view synthesis: the imagined view at each option's waypoint pose.

Kinds (``make_nvs(kind)``):

* ``warp`` (default; no privileged information) — a geometric NVS from what the agent has seen:
  all 6 panorama views' RGB-D are unprojected (z-depth, pinhole from :class:`Intrinsics`, view
  ``i`` turned left by 60° * i), moved into the imagined camera (level, same height) and
  z-buffered: per pixel the nearest point wins. Each point is splatted as a square centred on its
  projection, ``ceil(span) + 1`` pixels wide (2x2 when nothing changes scale, at most
  ``max_splat`` = 12), where ``span`` is the larger of the depth ratio ``z_source / z_new`` and
  the distance in the new image to the projections of its right and lower neighbours when they
  lie on the same surface (nearer than ``SURFACE_GAP + SURFACE_GAP_PER_M * z`` in 3D; farther is
  a depth edge, which stays a hole instead of being stretched over) — so surfaces approached or
  seen at a new angle show no pinholes. Pixels no point lands on are **holes**: ``hole_color``
  (magenta) in rgb, depth 0, semantic and instance -1; ``Option.hole_fraction`` is their share of
  the image. Source pixels reading the far clip (5.0 m: "at least 5 m", true distance unknown) are
  treated as unknown and not splatted, so they make holes, not fake walls at 5 m. Warped depth is
  z-depth in the new camera clipped to the sensor range like the real sensor. Semantic and instance
  maps are warped with the same winners (the offline planner reads them; they are privileged only
  insofar as it uses them).
* ``oracle`` — renders the true view at the imagined pose (``privileged.render_odom``); the
  paper's "Oracle" row. Privileged: :data:`PRIV_ORACLE_NVS`.
* ``none`` — each option shows its current panorama view unchanged.
* ``module:callable`` — a plugin (e.g. a learned NVS such as PolyOculus); contract in
  ``docs/nvs.md``: ``callable(rgb (H, W, 3) uint8, depth (H, W) float32, rel_pose (dx, dy,
  dtheta), intrinsics) -> rgb (H, W, 3) uint8`` (or a dict with ``rgb`` and optionally ``depth``,
  ``semantic``, ``instance``, ``hole_fraction``), called once per option with that option's
  panorama view and its waypoint relative to that view.

An option whose view is already known (imagination ``none`` copies the current views into its
options) is left as it is by every kind.
"""

from __future__ import annotations

import importlib
import math

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_data.poses import relative_pose
from imaginenav_eval.agent.types import (
    N_VIEWS,
    PRIV_ORACLE_NVS,
    VIEW_STEP,
    Intrinsics,
    Option,
    Variant,
    choose_variant,
    view_pose,
)

HOLE_COLOR = (255, 0, 255)
# neighbouring source pixels farther apart than this (metres, + per metre of depth) are on
# different surfaces: a depth edge, where the warp must leave a hole rather than stretch
SURFACE_GAP = 0.06
SURFACE_GAP_PER_M = 0.04


class NVS:
    name = "nvs"

    def __init__(self):
        self.privileged: list[str] = []

    def fill(self, options: list[Option], pano: dict, agent_pose, intr: Intrinsics, privileged=None) -> None:
        """Set ``rgb`` (and ``depth`` / ``semantic`` / ``instance`` where known) and ``hole_fraction``
        of every option that has no view yet."""
        todo = [o for o in options if o.rgb is None]
        if todo:
            self._fill(todo, pano, np.asarray(agent_pose, np.float64), intr, privileged)

    def _fill(self, options, pano, agent_pose, intr, privileged):
        raise NotImplementedError


# ----------------------------------------------------------------------------- none


class PassThroughNVS(NVS):
    name = "none"

    def _fill(self, options, pano, agent_pose, intr, privileged):
        for o in options:
            i = o.index
            o.rgb = np.asarray(pano["rgb"][i]).copy()
            o.depth = np.asarray(pano["depth"][i]).copy()
            o.semantic = np.asarray(pano["semantic"][i]).copy() if "semantic" in pano else None
            o.instance = np.asarray(pano["instance"][i]).copy() if "instance" in pano else None
            o.hole_fraction = 0.0


# ----------------------------------------------------------------------------- oracle


class OracleNVS(NVS):
    name = "oracle"

    def __init__(self):
        super().__init__()
        self.privileged = [PRIV_ORACLE_NVS]

    def _fill(self, options, pano, agent_pose, intr, privileged):
        if privileged is None:
            raise ValueError("nvs 'oracle' needs the privileged simulator access (render_odom)")
        for o in options:
            v = privileged.render_odom(o.pose)
            o.rgb = v["rgb"]
            o.depth = v.get("depth")
            o.semantic = v.get("semantic")
            o.instance = v.get("instance")
            o.hole_fraction = 0.0


# ----------------------------------------------------------------------------- warp


class PointCloud:
    """The panorama's points in the agent's frame (x right, y forward, up above the camera), kept
    on the (6, H, W) pixel grid so that neighbours are array slices."""

    def __init__(self, pano: dict, intr: Intrinsics):
        depth = np.asarray(pano["depth"], np.float32)
        if depth.ndim != 3 or depth.shape[0] != N_VIEWS:
            raise ValueError(f"panorama depth must be ({N_VIEWS}, H, W), got shape {depth.shape}")
        n, h, w = depth.shape
        if (w, h) != (intr.width, intr.height):
            raise ValueError(f"panorama is {w}x{h} but the intrinsics say {intr.width}x{intr.height}")
        lo, hi = intr.depth_range
        self.valid = np.isfinite(depth) & (depth > 0) & (depth < hi - 1e-4)  # far clip: unknown, not splatted
        z = np.where(self.valid, depth, np.float32(1.0))
        tx = ((np.arange(w, dtype=np.float32) + 0.5 - intr.cx) / intr.fx)[None, None, :]
        ty = ((np.arange(h, dtype=np.float32) + 0.5 - intr.cy) / intr.fy)[None, :, None]
        a = (VIEW_STEP * np.arange(n)).astype(np.float32)[:, None, None]
        ca, sa = np.cos(a), np.sin(a)
        xc = tx * z
        # view v is turned left by 60 deg * v: forward (-sin a, cos a), right (cos a, sin a)
        self.x = -sa * z + ca * xc
        self.y = ca * z + sa * xc
        self.up = -ty * z  # above the camera
        self.z = z  # z-depth in the source view (sets the splat size)
        # right / lower neighbour on the same surface? (farther apart: a depth edge, where the warp
        # leaves a hole rather than stretching the foreground over it)
        tol = SURFACE_GAP + SURFACE_GAP_PER_M * z
        self.same_right = np.zeros_like(self.valid)
        self.same_down = np.zeros_like(self.valid)
        for same, sl, nb in ((self.same_right, np.s_[:, :, :-1], np.s_[:, :, 1:]),
                             (self.same_down, np.s_[:, :-1, :], np.s_[:, 1:, :])):
            gap2 = ((self.x[nb] - self.x[sl]) ** 2 + (self.y[nb] - self.y[sl]) ** 2
                    + (self.up[nb] - self.up[sl]) ** 2)
            same[sl] = self.valid[sl] & self.valid[nb] & (gap2 < tol[sl] ** 2)
        self.rgb = np.asarray(pano["rgb"]).reshape(-1, 3)
        self.semantic = np.asarray(pano["semantic"]).reshape(-1) if "semantic" in pano else None
        self.instance = np.asarray(pano["instance"]).reshape(-1) if "instance" in pano else None
        self.n = depth.size


class WarpNVS(NVS):
    """Forward warping with a z-buffer; see the module docstring."""

    name = "warp"

    def __init__(self, hole_color=HOLE_COLOR, near: float = 0.1, max_splat: int = 12):
        super().__init__()
        if not 2 <= int(max_splat) <= 32:
            raise ValueError(f"max_splat must be in 2..32, got {max_splat}")
        self.max_splat = int(max_splat)
        self.hole_color = np.asarray(hole_color, np.uint8)
        self.near = float(near)

    def _fill(self, options, pano, agent_pose, intr, privileged):
        cloud = PointCloud(pano, intr)
        for o in options:
            rel = relative_pose(agent_pose, np.asarray(o.pose, np.float64))  # imagined camera in the agent frame
            self.render(cloud, rel, intr, o)

    def render(self, cloud: PointCloud, rel, intr: Intrinsics, out: Option | None = None) -> dict:
        """Warp ``cloud`` into a level camera at ``rel = (dx, dy, dtheta)`` (agent frame)."""
        w, h = intr.width, intr.height
        # camera axes in the agent frame: heading = pi/2 + dtheta measured from +x (right)
        th = math.pi / 2 + float(rel[2])
        cf, sf = np.float32(math.cos(th)), np.float32(math.sin(th))  # forward (cf, sf), right (sf, -cf)
        px = cloud.x - np.float32(rel[0])
        py = cloud.y - np.float32(rel[1])
        zc = px * cf + py * sf
        ok = cloud.valid & (zc > self.near)
        inv = np.float32(1.0) / np.where(ok, zc, np.float32(1.0))
        u = (px * sf - py * cf) * inv
        u *= np.float32(intr.fx)
        u += np.float32(intr.cx)
        v = cloud.up * inv
        v *= np.float32(-intr.fy)
        v += np.float32(intr.cy)
        # splat size: a source pixel seen from nearer covers mag = z_src / z_new pixels, and on a
        # surface the span to its right and lower neighbours' projections (surfaces seen at a
        # grazing angle, then head-on); a square of ceil(span) + 1 pixels (2x2 at the same distance)
        # centred on the projection, at most max_splat
        span = (cloud.z * inv).reshape(-1)
        ex = np.zeros_like(span)
        ey = np.zeros_like(span)
        uf, vf, okf = u.reshape(-1), v.reshape(-1), ok.reshape(-1)
        for same, off in ((cloud.same_right, 1), (cloud.same_down, w)):  # flat offsets of the neighbours
            use = same.reshape(-1)[:-off] & okf[:-off] & okf[off:]  # same_* is False across view edges
            ex[:-off] += np.abs(uf[off:] - uf[:-off]) * use
            ey[:-off] += np.abs(vf[off:] - vf[:-off]) * use
        np.maximum(span, ex, out=span)
        np.maximum(span, ey, out=span)
        pad = self.max_splat - 1
        idx = np.flatnonzero(ok & (u > -pad) & (u < w + pad) & (v > -pad) & (v < h + pad))
        zi = zc.reshape(-1)[idx]
        size = np.clip(np.ceil(span[idx]) + 1, 2, self.max_splat).astype(np.int64)
        bu = np.floor(u.reshape(-1)[idx] - 0.5 * size + 0.5).astype(np.int64)
        bv = np.floor(v.reshape(-1)[idx] - 0.5 * size + 0.5).astype(np.int64)
        inside = (bu >= -pad) & (bu <= w - 1) & (bv >= -pad) & (bv <= h - 1)
        idx, zi, size, bu, bv = idx[inside], zi[inside], size[inside], bu[inside], bv[inside]
        bits = max(1, int(cloud.n).bit_length())
        key = (np.minimum(zi * 1e4, 2.0 ** 30).astype(np.int64) << bits) | idx  # z in 0.1 mm steps
        # one z-buffer of splat origins per splat size, min-filtered over its size; the nearest
        # point wins per pixel over all of them
        wp, hp = w + pad, h + pad
        empty = np.iinfo(np.int64).max
        best = np.full((h, w), empty, np.int64)
        lin = (bv + pad) * wp + (bu + pad)
        for k in np.unique(size):
            sel = size == k
            zbuf = np.full(hp * wp, empty, np.int64)
            np.minimum.at(zbuf, lin[sel], key[sel])
            zbuf = zbuf.reshape(hp, wp)
            # pixel (r, c) is covered by the origins (r - j, c - i), 0 <= i, j < k (stored at + pad)
            rows = zbuf[pad:pad + h].copy()
            for j in range(1, int(k)):
                np.minimum(rows, zbuf[pad - j:pad - j + h], out=rows)
            cols = rows[:, pad:pad + w].copy()
            for i in range(1, int(k)):
                np.minimum(cols, rows[:, pad - i:pad - i + w], out=cols)
            np.minimum(best, cols, out=best)
        hole = best == empty
        src = np.where(hole, 0, best & ((1 << bits) - 1))  # flat index into the (6, H, W) sources
        rgb = cloud.rgb[src]
        rgb[hole] = self.hole_color
        lo, hi = intr.depth_range
        depth = np.clip(zc.reshape(-1)[src], lo, hi).astype(np.float32)
        depth[hole] = 0.0
        res = {"rgb": rgb, "depth": depth, "hole_fraction": float(hole.mean())}
        for k in ("semantic", "instance"):
            m = getattr(cloud, k)
            if m is not None:
                a = m[src].astype(np.int32)
                a[hole] = -1
                res[k] = a
            else:
                res[k] = None
        if out is not None:
            out.rgb, out.depth, out.semantic, out.instance = res["rgb"], res["depth"], res["semantic"], res["instance"]
            out.hole_fraction = res["hole_fraction"]
        return res


# ----------------------------------------------------------------------------- plugin


class PluginNVS(NVS):
    """``module:callable`` — see docs/nvs.md for the contract."""

    def __init__(self, spec: str, fn):
        super().__init__()
        self.name = spec
        self.fn = fn

    def _fill(self, options, pano, agent_pose, intr, privileged):
        h, w = intr.height, intr.width
        for o in options:
            i = o.index
            rel = relative_pose(view_pose(agent_pose, i), np.asarray(o.pose, np.float64))
            rgb_in = np.ascontiguousarray(pano["rgb"][i])
            depth_in = np.ascontiguousarray(pano["depth"][i], dtype=np.float32)
            res = self.fn(rgb_in.copy(), depth_in.copy(), tuple(float(v) for v in rel), intr)
            extra = {}
            if isinstance(res, dict):
                extra = res
                res = res.get("rgb")
            rgb = np.asarray(res) if res is not None else None
            if rgb is None or rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
                got = "nothing" if rgb is None else f"{rgb.dtype} array of shape {rgb.shape}"
                raise ValueError(f"nvs plugin {self.name}: must return a ({h}, {w}, 3) uint8 RGB image, got {got}")
            o.rgb = rgb
            o.depth = _optional(extra.get("depth"), (h, w), np.float32, self.name, "depth")
            o.semantic = _optional(extra.get("semantic"), (h, w), np.int32, self.name, "semantic")
            o.instance = _optional(extra.get("instance"), (h, w), np.int32, self.name, "instance")
            hf = extra.get("hole_fraction", 0.0)
            o.hole_fraction = float(hf) if hf is not None else 0.0


def _optional(a, shape, dtype, name, what):
    if a is None:
        return None
    a = np.asarray(a)
    if a.shape != shape:
        raise ValueError(f"nvs plugin {name}: '{what}' must have shape {shape}, got {a.shape}")
    return a.astype(dtype, copy=False)


def load_plugin(spec: str):
    """Import ``module:callable`` (the callable may be a dotted attribute path)."""
    mod_name, _, attr = spec.partition(":")
    if not mod_name or not attr:
        raise UserError(f"--nvs {spec}: a plugin is given as module:callable")
    try:
        obj = importlib.import_module(mod_name)
    except ImportError as exc:
        raise UserError(f"--nvs {spec}: cannot import module {mod_name!r} ({exc})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserError(f"--nvs {spec}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise UserError(f"--nvs {spec}: {attr!r} is not callable")
    return obj


# the family's table (see :class:`imaginenav_eval.agent.types.Variant`); besides these, any
# ``module:callable`` is a plugin (:class:`PluginNVS`, docs/nvs.md)
NVS_KINDS = {
    "warp": Variant(WarpNVS, "forward-warps the 6 RGB-D views into the imagined camera (holes magenta)"),
    "oracle": Variant(OracleNVS, "renders the true view at the imagined pose", privileged=(PRIV_ORACLE_NVS,)),
    "none": Variant(PassThroughNVS, "the current view (no synthesis)"),
}
PLUGIN = "module:callable"


def make_nvs(kind: str) -> NVS:
    """``warp`` | ``oracle`` | ``none`` (:data:`NVS_KINDS`) | ``module:callable`` (a plugin)."""
    if ":" in kind and kind not in NVS_KINDS:
        return PluginNVS(kind, load_plugin(kind))
    return choose_variant(NVS_KINDS, kind, "--nvs", PLUGIN).factory()
