"""Headless OpenGL renderer of a SceneMesh: RGB, z-depth and instance/semantic ids (moderngl, EGL)."""

from __future__ import annotations

import ctypes
import math
import os
import struct
import threading

import numpy as np

from .mesh import SceneMesh

__all__ = ["Renderer", "LIGHT_DIRECTION", "PANORAMA_VIEWS"]

PANORAMA_VIEWS = 6
# Directional light (world frame, pointing towards the light) and the wrap-around Lambert term
# shade = AMBIENT + DIFFUSE * (0.5 + 0.5 * n.L): every axis-aligned face direction gets its own
# brightness, and ceilings (n = -z) stay visible.
LIGHT_DIRECTION = (0.45, 0.25, 0.86)
AMBIENT = 0.40
DIFFUSE = 0.60
NEAR_PLANE = 0.01
FAR_PLANE = 200.0

_GL_COLOR = 0x1800
_GL_DEPTH = 0x1801

_VERTEX_SHADER = """
#version 330
uniform mat4 u_clip_from_world;
in vec3 in_position;
in vec2 in_uv;
in float in_shade;
in int in_layer;
in int in_instance;
in int in_category;
out vec2 v_uv;
out float v_shade;
out float v_depth;
flat out int v_layer;
flat out int v_instance;
flat out int v_category;
void main() {
    gl_Position = u_clip_from_world * vec4(in_position, 1.0);
    v_depth = gl_Position.w;  // z-depth: distance along the optical axis
    v_uv = in_uv;
    v_shade = in_shade;
    v_layer = in_layer;
    v_instance = in_instance;
    v_category = in_category;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2DArray u_textures;
in vec2 v_uv;
in float v_shade;
in float v_depth;
flat in int v_layer;
flat in int v_instance;
flat in int v_category;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
layout(location = 2) out int f_instance;
layout(location = 3) out int f_category;
void main() {
    vec3 albedo = texture(u_textures, vec3(v_uv, float(v_layer))).rgb;
    f_color = vec4(albedo * v_shade, 1.0);
    f_depth = v_depth;
    f_instance = v_instance;
    f_category = v_category;
}
"""

# One GL context per (process, thread), shared by all renderers created there. Keyed by the pid
# so that a forked child never uses its parent's context.
_CONTEXTS: dict = {}
_CONTEXTS_LOCK = threading.Lock()


def _create_context(backend: str):
    os.environ.setdefault("LP_NUM_THREADS", "0")  # llvmpipe's worker threads only slow 128x128 frames
    try:
        import moderngl
    except ImportError as e:  # pragma: no cover - moderngl is a declared dependency
        raise RuntimeError(f"the renderer needs moderngl and glcontext (pip install moderngl): {e}")
    attempts = []
    if backend in ("auto", "egl"):
        device = int(os.environ.get("IMAGINENAV_EGL_DEVICE", "0"))
        attempts.append(("egl", dict(backend="egl", device_index=device)))
    if backend == "auto":
        attempts.append(("default", {}))
    elif backend != "egl":
        attempts.append((backend, dict(backend=backend)))
    errors = []
    for name, settings in attempts:
        try:
            return moderngl.create_context(standalone=True, require=330, **settings)
        except Exception as e:  # glcontext raises bare Exceptions
            errors.append(f"{name}: {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}")
    raise RuntimeError(
        "cannot create a headless OpenGL 3.3 context ("
        + "; ".join(errors)
        + "); install EGL and Mesa's drivers (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri)"
        " or a GPU driver with EGL"
    )


def _shared_context(backend: str):
    key = (os.getpid(), threading.get_ident(), backend)
    with _CONTEXTS_LOCK:
        ctx = _CONTEXTS.get(key)
        if ctx is None:
            pid = os.getpid()
            for k in [k for k in _CONTEXTS if k[0] != pid]:
                del _CONTEXTS[k]  # inherited through fork: abandon, never touch it here
            ctx = _CONTEXTS[key] = _create_context(backend)
        return ctx


class _ClearBuffers:
    """glClearBuffer* through the context's own entry points (moderngl's clear is float-only)."""

    def __init__(self):
        egl = ctypes.CDLL("libEGL.so.1")
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        fv = egl.eglGetProcAddress(b"glClearBufferfv")
        iv = egl.eglGetProcAddress(b"glClearBufferiv")
        if not fv or not iv:
            raise RuntimeError("glClearBuffer* not found")
        self.fv = ctypes.CFUNCTYPE(None, ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_float))(fv)
        self.iv = ctypes.CFUNCTYPE(None, ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_int))(iv)


def _camera_basis(yaw: float, pitch: float):
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    forward = (cy * cp, sy * cp, sp)
    right = (sy, -cy, 0.0)
    up = (-cy * sp, -sy * sp, cp)
    return forward, right, up


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class Renderer:
    """Renders a :class:`SceneMesh` from floor poses; see :meth:`render` for the outputs.

    The camera sits ``camera_height`` metres above the floor at ``(x, y)``, looks along
    ``(cos yaw, sin yaw)`` tilted up by ``pitch`` radians. Images have row 0 at the top and
    column 0 at the left; the horizontal field of view is ``hfov_deg`` and pixels are square.
    The GL context is created lazily in the rendering process and thread (one shared per
    process and thread; a forked child makes its own).
    """

    def __init__(
        self,
        mesh: SceneMesh,
        width: int = 128,
        height: int = 128,
        hfov_deg: float = 79.0,
        camera_height: float = 0.88,
        depth_range=(0.5, 5.0),
        backend: str = "auto",
    ) -> None:
        if width < 1 or height < 1:
            raise ValueError("width and height must be positive")
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError("hfov_deg must be in (0, 180)")
        lo, hi = float(depth_range[0]), float(depth_range[1])
        if not 0.0 <= lo < hi:
            raise ValueError("depth_range must be (min, max) with 0 <= min < max")
        self.mesh = mesh
        self.width = int(width)
        self.height = int(height)
        self.hfov_deg = float(hfov_deg)
        self.camera_height = float(camera_height)
        self.depth_range = (lo, hi)
        self.backend = backend
        tan_h = math.tan(math.radians(self.hfov_deg) / 2.0)
        self._sx = 1.0 / tan_h
        self._sy = self.width / (self.height * tan_h)
        self.vfov_deg = math.degrees(2.0 * math.atan(tan_h * self.height / self.width))
        self._vertices = self._vertex_array(mesh)
        self._gl = None
        self._gl_key = None

    # -- scene upload -------------------------------------------------------------------------

    @staticmethod
    def _vertex_array(mesh: SceneMesh) -> np.ndarray:
        """Interleaved vertices, triangles ordered objects, walls, then floor/ceiling (early-z)."""
        n = len(mesh.positions)
        if n % 3:
            raise ValueError("SceneMesh.positions must hold whole triangles")
        dtype = np.dtype([("pos", "<f4", 3), ("uv", "<f4", 2), ("shade", "<f4"),
                          ("layer", "<i4"), ("instance", "<i4"), ("category", "<i4")])
        v = np.zeros(n, dtype)
        v["pos"] = mesh.positions
        v["uv"] = mesh.uvs
        light = np.asarray(LIGHT_DIRECTION, np.float64)
        light /= np.linalg.norm(light)
        normals = np.asarray(mesh.normals, np.float64)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / np.where(norm > 0, norm, 1.0)
        v["shade"] = AMBIENT + DIFFUSE * (0.5 + 0.5 * normals @ light)
        v["layer"] = mesh.material
        instance = np.asarray(mesh.instance, np.int64)
        v["instance"] = instance
        lut = mesh.instance_to_category()
        if n and (instance.min() < 0 or instance.max() >= len(lut)):
            raise ValueError("mesh instance ids must index SceneMesh.instances")
        v["category"] = lut[instance] if n else 0
        # sort key per triangle: 0 objects, 1 walls and other structure, 2 floor/ceiling
        tri_inst = instance[0::3]
        tri_nz = np.abs(normals[0::3, 2]) > 0.99
        key = np.where(tri_inst > 0, 0, np.where(tri_nz, 2, 1))
        order = np.argsort(key, kind="stable")
        return v.reshape(-1, 3)[order].reshape(-1)

    def _ensure_gl(self):
        key = (os.getpid(), threading.get_ident())
        if self._gl is not None and self._gl_key == key:
            return self._gl
        self._gl = None  # objects of another process/thread's context: abandon
        ctx = _shared_context(self.backend)
        import moderngl

        gl = {"ctx": ctx}
        prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        gl["prog"] = prog
        gl["clip"] = prog["u_clip_from_world"]
        vbo = ctx.buffer(self._vertices.tobytes())
        gl["vbo"] = vbo
        gl["vao"] = ctx.vertex_array(
            prog,
            [(vbo, "3f 2f 1f 1i 1i 1i", "in_position", "in_uv", "in_shade", "in_layer",
              "in_instance", "in_category")],
            skip_errors=True,
        )
        gl["n_vertices"] = len(self._vertices)
        textures = np.ascontiguousarray(self.mesh.textures, dtype=np.uint8)
        if textures.ndim != 4 or textures.shape[1] != textures.shape[2] or textures.shape[3] != 3:
            raise ValueError("SceneMesh.textures must be (L, S, S, 3) uint8")
        n_layers, size = textures.shape[0], textures.shape[1]
        # glTF / trimesh convention: v = 0 is the bottom row of the image
        tex = ctx.texture_array((size, size, n_layers), 3, textures[:, ::-1].tobytes())
        tex.repeat_x = tex.repeat_y = True
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        gl["tex"] = tex
        if "u_textures" in prog:
            prog["u_textures"].value = 0
        w, h = self.width, self.height
        gl["rb"] = [
            ctx.renderbuffer((w, h), 4),
            ctx.renderbuffer((w, h), 1, dtype="f4"),
            ctx.renderbuffer((w, h), 1, dtype="i4"),
            ctx.renderbuffer((w, h), 1, dtype="i4"),
        ]
        gl["zb"] = ctx.depth_renderbuffer((w, h))
        gl["fbo"] = ctx.framebuffer(gl["rb"], gl["zb"])
        gl["clear"] = _ClearBuffers()
        gl["c0f"] = (ctypes.c_float * 4)(0.0, 0.0, 0.0, 1.0)
        gl["cinf"] = (ctypes.c_float * 4)(math.inf, 0.0, 0.0, 0.0)
        gl["c0i"] = (ctypes.c_int * 4)(0, 0, 0, 0)
        gl["c1f"] = (ctypes.c_float * 4)(1.0, 0.0, 0.0, 0.0)
        self._gl = gl
        self._gl_key = key
        return gl

    @property
    def device_info(self) -> str:
        """The GL renderer string, e.g. ``llvmpipe (LLVM 15.0.6, 256 bits)`` or a GPU's name."""
        ctx = self._ensure_gl()["ctx"]
        return f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"

    # -- rendering ----------------------------------------------------------------------------

    def _clip_matrix(self, x, y, yaw, pitch, cam_h) -> bytes:
        """Column-major clip-from-world matrix; clip y is flipped so that row 0 is the top."""
        f, r, u = _camera_basis(yaw, pitch)
        e = (x, y, cam_h)
        n, fa = NEAR_PLANE, FAR_PLANE
        a = -(fa + n) / (fa - n)
        b = -2.0 * fa * n / (fa - n)
        sx, sy = self._sx, self._sy
        fe, re, ue = _dot(f, e), _dot(r, e), _dot(u, e)
        rows = (
            (sx * r[0], sx * r[1], sx * r[2], -sx * re),
            (-sy * u[0], -sy * u[1], -sy * u[2], sy * ue),
            (-a * f[0], -a * f[1], -a * f[2], a * fe + b),
            (f[0], f[1], f[2], -fe),
        )
        return struct.pack("16f", *(rows[i][j] for j in range(4) for i in range(4)))

    def _begin(self, gl):
        ctx = gl["ctx"]
        import moderngl

        gl["fbo"].use()
        ctx.enable_only(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        ctx.front_face = "cw"  # clip y is flipped, so outward CCW faces arrive clockwise
        ctx.cull_face = "back"
        gl["tex"].use(0)

    def _draw(self, gl, matrix: bytes):
        clear = gl["clear"]
        clear.fv(_GL_COLOR, 0, gl["c0f"])
        clear.fv(_GL_COLOR, 1, gl["cinf"])
        clear.iv(_GL_COLOR, 2, gl["c0i"])
        clear.iv(_GL_COLOR, 3, gl["c0i"])
        clear.fv(_GL_DEPTH, 0, gl["c1f"])
        gl["clip"].write(matrix)
        gl["vao"].render(vertices=gl["n_vertices"])

    def _read(self, gl, outputs, out: dict, offset: int):
        fbo = gl["fbo"]
        wh = self.width * self.height
        if "rgb" in out:
            fbo.read_into(out["rgb"], components=3, attachment=0, dtype="f1", write_offset=3 * wh * offset)
        if "depth" in out or "raw_depth" in out:
            target = out.get("raw_depth", out.get("depth"))
            fbo.read_into(target, components=1, attachment=1, dtype="f4", write_offset=4 * wh * offset)
        if "instance" in out:
            fbo.read_into(out["instance"], components=1, attachment=2, dtype="i4", write_offset=4 * wh * offset)
            fbo.read_into(out["semantic"], components=1, attachment=3, dtype="i4", write_offset=4 * wh * offset)

    def _allocate(self, outputs, lead=()):
        h, w = self.height, self.width
        out = {}
        unknown = set(outputs) - {"rgb", "depth", "raw_depth", "semantic", "instance"}
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}")
        if "rgb" in outputs:
            out["rgb"] = np.empty(lead + (h, w, 3), np.uint8)
        if "raw_depth" in outputs:
            out["raw_depth"] = np.empty(lead + (h, w), np.float32)
        elif "depth" in outputs:
            out["depth"] = np.empty(lead + (h, w), np.float32)
        if "semantic" in outputs or "instance" in outputs:
            out["instance"] = np.empty(lead + (h, w), np.int32)
            out["semantic"] = np.empty(lead + (h, w), np.int32)
        return out

    def _finish(self, out, outputs):
        lo, hi = self.depth_range
        if "raw_depth" in out and "depth" in outputs:
            out["depth"] = np.clip(out["raw_depth"], lo, hi)
        elif "depth" in out:
            np.clip(out["depth"], lo, hi, out=out["depth"])
        return out

    def render(self, x, y, yaw, pitch=0.0, camera_height=None, outputs=("rgb", "depth", "semantic")) -> dict:
        """One view. Returns the requested arrays (row 0 = top of the image):

        ``rgb`` uint8 (H, W, 3); ``depth`` float32 (H, W) z-depth in metres clipped to
        ``depth_range`` (no geometry counts as beyond the maximum); ``raw_depth`` the same
        unclipped (``inf`` where nothing was hit); with ``semantic``: ``instance`` int32 (H, W)
        mesh instance ids (0 = structure) and ``semantic`` int32 (H, W) category indices.
        """
        gl = self._ensure_gl()
        cam_h = self.camera_height if camera_height is None else float(camera_height)
        out = self._allocate(outputs)
        self._begin(gl)
        self._draw(gl, self._clip_matrix(float(x), float(y), float(yaw), float(pitch), cam_h))
        self._read(gl, outputs, out, 0)
        return self._finish(out, outputs)

    def render_panorama(self, x, y, yaw, pitch=0.0, camera_height=None, outputs=("rgb", "depth", "semantic")) -> dict:
        """Six views at headings ``yaw + i * 60°`` (turning left); arrays get a leading axis of 6.

        View ``i`` is bit-identical to ``render(x, y, yaw + i * pi / 3, pitch)``.
        """
        gl = self._ensure_gl()
        cam_h = self.camera_height if camera_height is None else float(camera_height)
        x, y, yaw, pitch = float(x), float(y), float(yaw), float(pitch)
        out = self._allocate(outputs, (PANORAMA_VIEWS,))
        self._begin(gl)
        for i in range(PANORAMA_VIEWS):
            self._draw(gl, self._clip_matrix(x, y, yaw + i * math.pi / 3, pitch, cam_h))
            self._read(gl, outputs, out, i)
        return self._finish(out, outputs)

    def close(self) -> None:
        """Release this renderer's GL objects (the shared context stays for other renderers)."""
        gl, self._gl = self._gl, None
        if gl is None or self._gl_key != (os.getpid(), threading.get_ident()):
            return
        for name in ("vao", "vbo", "prog", "tex", "fbo", "zb"):
            gl[name].release()
        for rb in gl["rb"]:
            rb.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
