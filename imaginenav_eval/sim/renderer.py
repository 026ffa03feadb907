"""Headless OpenGL renderer of a SceneMesh: RGB, z-depth, instance and semantic ids (moderngl)."""

from __future__ import annotations

import math
import os
import struct
import threading

import numpy as np

from . import CAMERA_HEIGHT, DEPTH_RANGE, HFOV_DEG
from .mesh import SceneMesh

__all__ = ["Renderer", "PANORAMA_VIEWS", "OUTPUTS"]

PANORAMA_VIEWS = 6
OUTPUTS = ("rgb", "depth", "raw_depth", "semantic", "instance")

# Lighting, baked per vertex: shade = AMBIENT + DIFFUSE * (0.5 + 0.5 * n.L) ("wrapped" Lambert)
# with L pointing towards a fixed directional light. Each of the six axis directions gets its own
# brightness (floor 0.96, +x 0.84, +y 0.78, -y 0.62, -x 0.56, ceiling 0.44).
LIGHT_DIRECTION = (0.45, 0.25, 0.86)
AMBIENT = 0.40
DIFFUSE = 0.60

NEAR_PLANE = 0.01  # metres; geometry nearer than this is clipped away
FAR_PLANE = 200.0
# Front-to-back draw order: triangles are pre-sorted by distance from the centre of each floor
# cell of this size (metres), so that early depth testing skips most hidden fragments.
SORT_CELL = 1.0
SORT_MAX_BYTES = 32 << 20  # the cell size grows for huge scenes to keep the index buffer small
# Texture filters (minification, magnification). Against an 8x8-supersampled reference at
# 128x128 (64-pixel textures) trilinear scored 40.0 dB PSNR, "bilinear_mip" 39.5 and
# "bilinear" 37.8, costing about 490, 440 and 400 us per frame on one llvmpipe core.
TEXTURE_FILTERS = {
    "trilinear": ("LINEAR_MIPMAP_LINEAR", "LINEAR"),
    "bilinear_mip": ("LINEAR_MIPMAP_NEAREST", "LINEAR"),  # bilinear in the nearest mip level
    "bilinear": ("LINEAR", "LINEAR"),
}

_VERTEX_DTYPE = np.dtype(
    [("position", "<f4", 3), ("uv", "<f4", 2), ("shade", "<f4"),
     ("layer", "<i4"), ("instance", "<i4")]
)
_VERTEX_FORMAT = ("3f 2f 1f 1i 1i", "in_position", "in_uv", "in_shade", "in_layer", "in_instance")

_VERTEX_SHADER = """
#version 330
uniform mat4 u_clip_from_world;
in vec3 in_position;
in vec2 in_uv;
in float in_shade;
in int in_layer;
in int in_instance;
out vec2 v_uv;
out float v_shade;
out float v_depth;
flat out int v_layer;
flat out int v_instance;
void main() {
    gl_Position = u_clip_from_world * vec4(in_position, 1.0);
    v_depth = gl_Position.w;  // perspective clip w = distance along the optical axis
    v_uv = in_uv;
    v_shade = in_shade;
    v_layer = in_layer;
    v_instance = in_instance;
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
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
layout(location = 2) out int f_instance;
void main() {
    f_color = vec4(texture(u_textures, vec3(v_uv, float(v_layer))).rgb * v_shade, 1.0);
    f_depth = v_depth;
    f_instance = v_instance;
}
"""

# One GL context per thread and backend, shared by every renderer used there; kept in
# thread-local storage so that a new thread (even one reusing a dead thread's id) makes its own.
# After a fork the child's copy belongs to the parent: it is kept referenced but never touched
# (releasing it in the child could disturb the parent's driver state) and a new one is made.
_LOCAL = threading.local()
_INHERITED: list = []


def _create_context(backend: str):
    # llvmpipe's worker threads only slow down frames this small; one process per core instead.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    import moderngl

    attempts = []
    if backend in ("auto", "egl"):
        device = int(os.environ.get("IMAGINENAV_EGL_DEVICE", "0"))
        attempts.append(("egl", {"backend": "egl", "device_index": device}))
    if backend == "auto":
        attempts.append(("platform default", {}))
    elif backend != "egl":
        attempts.append((backend, {"backend": backend}))
    errors = []
    for name, settings in attempts:
        try:
            return moderngl.create_context(standalone=True, require=330, **settings)
        except Exception as e:  # glcontext raises plain Exception
            message = " ".join(str(e).split()) or type(e).__name__
            errors.append(f"{name}: {message}")
    raise RuntimeError(
        "cannot create a headless OpenGL 3.3 context (" + "; ".join(errors) + "); install EGL "
        "and Mesa's drivers (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) or a GPU "
        "driver with EGL"
    )


def _thread_contexts() -> dict:
    """backend -> context of the calling thread in this process."""
    contexts = getattr(_LOCAL, "contexts", None)
    pid = os.getpid()
    if contexts is None or _LOCAL.pid != pid:
        if contexts:
            _INHERITED.append(contexts)
        contexts = _LOCAL.contexts = {}
        _LOCAL.pid = pid
    return contexts


def _current_context(backend: str):
    """The calling thread's shared context for ``backend``, created if needed and made current."""
    contexts = _thread_contexts()
    ctx = contexts.get(backend)
    if ctx is None:
        ctx = contexts[backend] = _create_context(backend)
    # make it current (about a microsecond): other GL code in this thread may have switched
    ctx.__enter__()
    return ctx


def _camera_axes(yaw: float, pitch: float):
    """(forward, right, up) unit vectors in the world frame (z up, yaw CCW from +x, pitch up)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    return (cy * cp, sy * cp, sp), (sy, -cy, 0.0), (-cy * sp, -sy * sp, cp)


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class _Target:
    """One set of render targets: colour, linear depth and instance id, plus a z-buffer.

    One clear writes 0 everywhere (0.0 has the bit pattern of integer 0, so the id target reads
    back 0); a linear depth of 0 — nearer than the near plane, so never drawn — means "nothing
    hit" and becomes +inf on read-back. The category map is looked up from the instance ids on
    the CPU (one attachment and one read-back fewer per view).
    """

    def __init__(self, ctx, width: int, height: int):
        size = (width, height)
        self.color = ctx.renderbuffer(size, 4)
        self.depth = ctx.renderbuffer(size, 1, dtype="f4")
        self.instance = ctx.renderbuffer(size, 1, dtype="i4")
        self.zbuffer = ctx.depth_renderbuffer(size)
        self.fbo = ctx.framebuffer([self.color, self.depth, self.instance], self.zbuffer)

    def clear(self) -> None:
        self.fbo.use()
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)

    def release(self) -> None:
        for obj in (self.fbo, self.color, self.depth, self.instance, self.zbuffer):
            obj.release()


class _TargetPool:
    """The render targets of one image size: one for single views, up to six for panoramas."""

    def __init__(self, ctx, width: int, height: int):
        self.ctx, self.size = ctx, (width, height)
        self.targets = [_Target(ctx, width, height)]

    def get(self, n: int) -> list:
        while len(self.targets) < n:
            self.targets.append(_Target(self.ctx, *self.size))
        return self.targets[:n]

    def release(self) -> None:
        for target in self.targets:
            target.release()


def _make_textures(ctx, textures: np.ndarray, texture_filter: str):
    import moderngl

    n_layers, size = textures.shape[0], textures.shape[1]
    # v = 0 is the bottom row of the image, as in trimesh/OpenGL (and so in the .glb export)
    tex = ctx.texture_array((size, size, n_layers), 3, textures[:, ::-1].tobytes())
    tex.repeat_x = tex.repeat_y = True
    minify, magnify = TEXTURE_FILTERS[texture_filter]
    if minify != "LINEAR":
        tex.build_mipmaps()
    tex.filter = (getattr(moderngl, minify), getattr(moderngl, magnify))
    return tex


class _Shared:
    """GL objects that every renderer of one context can use, made once per context: the shader
    program, and (reference counted, keyed by content) texture arrays and render targets.

    Renderers of different houses use the same texture stack and image size, so a new house
    only uploads its vertex and index buffers (no shader compile, texture upload or mipmaps).
    Drawing is synchronous (each render clears, draws and reads back its targets within one
    call), so renderers of one thread can share targets. Idle entries (no renderer using them)
    are kept for the next renderer, up to ``KEEP_IDLE``, then released.
    """

    KEEP_IDLE = 4

    def __init__(self, ctx):
        self.ctx = ctx
        self.program = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.clip_uniform = self.program["u_clip_from_world"]
        self.program["u_textures"].value = 0
        self._entries: dict = {}  # key -> [GL object with .release(), number of users]

    @staticmethod
    def of(ctx) -> "_Shared":
        shared = ctx.extra
        if not isinstance(shared, _Shared):
            shared = ctx.extra = _Shared(ctx)
        return shared

    def acquire(self, key, make):
        entry = self._entries.pop(key, None) or [make(), 0]
        entry[1] += 1
        self._entries[key] = entry  # most recently used last
        return entry[0]

    def release(self, key) -> None:
        entry = self._entries.get(key)
        if entry is None:
            return
        entry[1] -= 1
        idle = [k for k, (_, users) in self._entries.items() if users <= 0]
        for k in idle[:max(0, len(idle) - self.KEEP_IDLE)]:
            self._entries.pop(k)[0].release()


class _Scene:
    """The GL objects of one renderer inside the shared context of its process and thread: its
    own vertex and index buffers, and the context's shared program, textures and targets."""

    def __init__(self, ctx, renderer: "Renderer"):
        import hashlib

        import moderngl

        self.ctx = ctx
        self.flags = moderngl.DEPTH_TEST | moderngl.CULL_FACE
        self.shared = shared = _Shared.of(ctx)
        self.program, self.clip_uniform = shared.program, shared.clip_uniform
        vertices, order = renderer._vertices, renderer._order
        self.order = order
        # GL buffers cannot be empty: an empty mesh gets a dummy vertex and index. The index
        # buffer has one slot per floor cell, filled when a camera first stands in that cell.
        self.vbo = ctx.buffer(vertices.tobytes() or bytes(_VERTEX_DTYPE.itemsize))
        self.ibo = ctx.buffer(reserve=max(4, 4 * order.slot * order.n_cells))
        self.uploaded: set[int] = set()
        self.vao = ctx.vertex_array(self.program, [(self.vbo, *_VERTEX_FORMAT)],
                                    index_buffer=self.ibo, index_element_size=4)
        textures = np.ascontiguousarray(renderer.mesh.textures, dtype=np.uint8)
        if len(textures) == 0:  # a mesh without materials: one white layer
            textures = np.full((1, 1, 1, 3), 255, np.uint8)
        digest = hashlib.blake2b(textures.data, digest_size=16).hexdigest()
        self.keys = [("textures", textures.shape, digest, renderer.texture_filter),
                     ("targets", renderer.width, renderer.height)]
        self.textures = shared.acquire(self.keys[0],
                                       lambda: _make_textures(ctx, textures, renderer.texture_filter))
        self.pool = shared.acquire(self.keys[1], lambda: _TargetPool(ctx, renderer.width, renderer.height))
        self.targets = self.pool.get(1)

    def panorama_targets(self, width, height):
        return self.pool.get(PANORAMA_VIEWS)

    def cell_range(self, x: float, y: float) -> tuple[int, int]:
        """(first index, count) of the draw list for a camera at (x, y), uploaded on first use."""
        k = self.order.cell_of(x, y)
        indices = self.order.cell_indices(k)
        if k not in self.uploaded:
            if len(indices):
                self.ibo.write(indices.tobytes(), offset=4 * k * self.order.slot)
            self.uploaded.add(k)
        return k * self.order.slot, len(indices)

    def begin(self) -> None:
        """Set the context state this renderer needs (another renderer may have changed it)."""
        ctx = self.ctx
        ctx.enable_only(self.flags)
        ctx.front_face = "cw"  # clip y is flipped (row 0 on top), which mirrors the winding
        ctx.cull_face = "back"
        ctx.depth_func = "<"
        self.textures.use(0)

    def draw(self, target: _Target, clip_from_world: bytes, first: int, count: int) -> None:
        target.clear()
        self.clip_uniform.write(clip_from_world)
        if count:
            self.vao.render(vertices=count, first=first)

    def release(self) -> None:
        for obj in (self.vao, self.ibo, self.vbo):
            obj.release()
        for key in self.keys:
            self.shared.release(key)


class Renderer:
    """Renders a :class:`SceneMesh` from floor poses (see :meth:`render` for the outputs).

    The camera sits ``camera_height`` metres above the floor at ``(x, y)`` and looks along
    ``(cos yaw, sin yaw)``, tilted up by ``pitch`` radians. Images have row 0 at the top and
    column 0 at the left; ``hfov_deg`` is the horizontal field of view and pixels are square.
    The OpenGL context is made lazily by the first call that needs it, in the calling process
    and thread (EGL: the GPU where EGL finds one, else Mesa's llvmpipe on the CPU), and shared
    by all renderers of that thread. ``backend``: ``"auto"`` (EGL, then the platform's default),
    ``"egl"``, or another glcontext backend name. ``texture_filter``: see ``TEXTURE_FILTERS``.
    """

    def __init__(
        self,
        mesh: SceneMesh,
        width: int = 128,
        height: int = 128,
        hfov_deg: float = HFOV_DEG,
        camera_height: float = CAMERA_HEIGHT,
        depth_range=DEPTH_RANGE,
        backend: str = "auto",
        *,
        texture_filter: str = "bilinear_mip",
    ) -> None:
        if texture_filter not in TEXTURE_FILTERS:
            raise ValueError(f"texture_filter must be one of {sorted(TEXTURE_FILTERS)}")
        if width < 1 or height < 1:
            raise ValueError("width and height must be positive")
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError("hfov_deg must be in (0, 180)")
        lo, hi = float(depth_range[0]), float(depth_range[1])
        if not 0.0 <= lo < hi:
            raise ValueError("depth_range must be (min, max) with 0 <= min < max")
        textures = np.asarray(mesh.textures)
        if textures.ndim != 4 or textures.shape[1] != textures.shape[2] or textures.shape[3] != 3:
            raise ValueError("SceneMesh.textures must be a (L, S, S, 3) uint8 array")
        self.mesh = mesh
        self.width = int(width)
        self.height = int(height)
        self.hfov_deg = float(hfov_deg)
        self.camera_height = float(camera_height)
        self.depth_range = (lo, hi)
        self.backend = backend
        self.texture_filter = texture_filter
        tan_half_h = math.tan(math.radians(self.hfov_deg) / 2.0)
        tan_half_v = tan_half_h * self.height / self.width
        self.vfov_deg = math.degrees(2.0 * math.atan(tan_half_v))
        self._scale_x = 1.0 / tan_half_h
        self._scale_y = 1.0 / tan_half_v
        self._vertices = _vertex_array(mesh)
        self._category_lut = np.asarray(mesh.instance_to_category(), np.int32)
        if len(self._category_lut) == 0:
            self._category_lut = np.zeros(1, np.int32)
        self._order = _DrawOrder(self._vertices, self.camera_height)
        self._scene: _Scene | None = None

    # -- GL objects ---------------------------------------------------------------------------

    def _gl(self) -> _Scene:
        ctx = _current_context(self.backend)
        scene = self._scene
        if scene is None or scene.ctx is not ctx:
            # first use, or now in a forked child or another thread: the old objects belong to
            # a context that is not current here, so they are dropped without a GL call
            self._scene = None
            self._scene = scene = _Scene(ctx, self)
        return scene

    @property
    def device_info(self) -> str:
        """GL renderer and version, e.g. ``llvmpipe (LLVM 15.0.6, 256 bits) / OpenGL 4.5 ...``."""
        info = self._gl().ctx.info
        return f"{info['GL_RENDERER']} / OpenGL {info['GL_VERSION']}"

    def close(self) -> None:
        """Release this renderer's GL objects; the shared context stays for other renderers."""
        scene, self._scene = self._scene, None
        if scene is not None and _thread_contexts().get(self.backend) is scene.ctx:
            scene.ctx.__enter__()
            scene.release()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- rendering ----------------------------------------------------------------------------

    def _clip_from_world(self, x: float, y: float, yaw: float, pitch: float, z: float) -> bytes:
        """Column-major projection x view matrix. Clip y is negated so that row 0 is the top."""
        f, r, u = _camera_axes(yaw, pitch)
        eye = (x, y, z)
        a = -(FAR_PLANE + NEAR_PLANE) / (FAR_PLANE - NEAR_PLANE)
        b = -2.0 * FAR_PLANE * NEAR_PLANE / (FAR_PLANE - NEAR_PLANE)
        sx, sy = self._scale_x, self._scale_y
        fe, re, ue = _dot(f, eye), _dot(r, eye), _dot(u, eye)
        rows = (
            (sx * r[0], sx * r[1], sx * r[2], -sx * re),
            (-sy * u[0], -sy * u[1], -sy * u[2], sy * ue),
            (-a * f[0], -a * f[1], -a * f[2], a * fe + b),
            (f[0], f[1], f[2], -fe),
        )
        return struct.pack("16f", *(rows[i][j] for j in range(4) for i in range(4)))

    def _allocate(self, outputs, lead=()) -> dict:
        wanted = set(outputs)
        unknown = wanted.difference(OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; choose from {OUTPUTS}")
        shape = lead + (self.height, self.width)
        out = {}
        if "rgb" in wanted:
            out["rgb"] = np.empty(shape + (3,), np.uint8)
        if "depth" in wanted or "raw_depth" in wanted:
            out["raw_depth"] = np.empty(shape, np.float32)
        if "semantic" in wanted or "instance" in wanted:
            out["instance"] = np.empty(shape, np.int32)
            out["semantic"] = np.empty(shape, np.int32)
        return out

    def _read(self, target: _Target, out: dict, view: int) -> None:
        fbo, n = target.fbo, self.width * self.height
        if "rgb" in out:
            fbo.read_into(out["rgb"], components=3, attachment=0, write_offset=3 * n * view)
        if "raw_depth" in out:
            fbo.read_into(out["raw_depth"], components=1, attachment=1, dtype="f4",
                          write_offset=4 * n * view)
        if "instance" in out:
            fbo.read_into(out["instance"], components=1, attachment=2, dtype="i4",
                          write_offset=4 * n * view)

    def _finish(self, out: dict, outputs) -> dict:
        if "instance" in out:
            np.take(self._category_lut, out["instance"], out=out["semantic"], mode="clip")
        if "raw_depth" in out:
            raw = out["raw_depth"]
            raw[raw == 0.0] = np.inf  # cleared, never drawn: nothing hit
            lo, hi = self.depth_range
            if "raw_depth" not in outputs:
                raw = out.pop("raw_depth")
                out["depth"] = np.clip(raw, lo, hi, out=raw)
            elif "depth" in outputs:
                out["depth"] = np.clip(out["raw_depth"], lo, hi)
        return out

    def render(self, x, y, yaw, pitch=0.0, camera_height=None,
               outputs=("rgb", "depth", "semantic")) -> dict:
        """Render one view; returns a dict of freshly allocated arrays (row 0 = top):

        - ``rgb``: uint8 (H, W, 3);
        - ``depth``: float32 (H, W) z-depth in metres (distance along the optical axis, like
          Habitat's depth sensor) clipped to ``depth_range``; where nothing is hit it is the max;
        - ``raw_depth``: float32 (H, W) unclipped z-depth, ``inf`` where nothing is hit;
        - ``semantic`` (or ``instance``): both ``instance`` int32 (H, W), the mesh instance id
          (0 = structure), and ``semantic`` int32 (H, W), its ``mesh.instance_to_category()``.
        """
        scene = self._gl()
        z = self.camera_height if camera_height is None else float(camera_height)
        x, y = float(x), float(y)
        out = self._allocate(outputs)
        scene.begin()
        first, count = scene.cell_range(x, y)
        target = scene.targets[0]
        scene.draw(target, self._clip_from_world(x, y, float(yaw), float(pitch), z), first, count)
        self._read(target, out, 0)
        return self._finish(out, outputs)

    def render_panorama(self, x, y, yaw, pitch=0.0, camera_height=None,
                        outputs=("rgb", "depth", "semantic")) -> dict:
        """Six views at headings ``yaw + i * 60°`` (turning left); arrays get a leading axis of 6.

        View ``i`` is bit-identical to ``render(x, y, yaw + i * pi / 3, pitch)``: every view is
        drawn into its own framebuffer of the single-view size, and all are read back at the end.
        """
        scene = self._gl()
        z = self.camera_height if camera_height is None else float(camera_height)
        x, y, yaw, pitch = float(x), float(y), float(yaw), float(pitch)
        out = self._allocate(outputs, (PANORAMA_VIEWS,))
        scene.begin()
        first, count = scene.cell_range(x, y)
        targets = scene.panorama_targets(self.width, self.height)
        for i, target in enumerate(targets):
            heading = yaw + i * math.pi / 3
            scene.draw(target, self._clip_from_world(x, y, heading, pitch, z), first, count)
        for i, target in enumerate(targets):
            self._read(target, out, i)
        return self._finish(out, outputs)


def _vertex_array(mesh: SceneMesh) -> np.ndarray:
    """Interleaved vertices with the lighting baked in."""
    n = len(mesh.positions)
    if n % 3:
        raise ValueError("SceneMesh.positions must hold whole triangles (3 vertices each)")
    v = np.zeros(n, _VERTEX_DTYPE)
    if n == 0:
        return v
    instance = np.asarray(mesh.instance, np.int64)
    lut = mesh.instance_to_category()
    if instance.min() < 0 or instance.max() >= len(lut):
        raise ValueError("mesh instance ids must index SceneMesh.instances")
    layer = np.asarray(mesh.material, np.int64)
    if layer.min() < 0 or layer.max() >= len(mesh.textures):
        raise ValueError("mesh material ids must index SceneMesh.textures")
    normals = np.asarray(mesh.normals, np.float64)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = normals / np.where(length > 0, length, 1.0)
    light = np.asarray(LIGHT_DIRECTION, np.float64) / np.linalg.norm(LIGHT_DIRECTION)
    v["position"] = mesh.positions
    v["uv"] = mesh.uvs
    v["shade"] = AMBIENT + DIFFUSE * (0.5 + 0.5 * normals @ light)
    v["layer"] = layer
    v["instance"] = instance
    return v


class _DrawOrder:
    """Per floor cell, the triangles to draw and their order (an index list), made on first use.

    For a camera anywhere in the cell, objects and walls come nearest first (distance from the
    cell centre to each triangle's bounding box), then the floor and ceiling (structure
    triangles facing ±z), which cover most of the screen but are mostly hidden, so early depth
    testing rejects them cheaply. Triangles that face away from every point of the cell (a cell
    on the grid's border reaches to infinity outwards; heights are unbounded) are left out:
    back-face culling would drop them anyway, so the images do not change. A cell's list is
    computed when a camera first stands in it (an episode visits a few of a house's ~100 cells),
    and lies at ``cell * slot`` in the renderer's index buffer (``slot``: 3 indices per triangle).
    """

    def __init__(self, vertices: np.ndarray, camera_height: float):
        n_tri = len(vertices) // 3
        self.camera_height = camera_height
        self._lists: dict[int, np.ndarray] = {}
        if n_tri == 0:
            self.origin, self.cell, self.shape = (0.0, 0.0), 1.0, (1, 1)
            self.slot, self._front = 0, None
            return
        corners = vertices["position"].reshape(n_tri, 3, 3).astype(np.float64)
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(normal, axis=1)
        unit_z = np.abs(normal[:, 2]) / np.maximum(length, 1e-30)
        background = (vertices["instance"][0::3] == 0) & (unit_z > 0.99)
        front, back = np.flatnonzero(~background), np.flatnonzero(background)

        x0, y0 = lo[:, 0].min(), lo[:, 1].min()
        extent = np.maximum(hi[:, :2].max(axis=0) - (x0, y0), 1e-6)
        cell = max(SORT_CELL, math.sqrt(extent[0] * extent[1] * 12 * n_tri / SORT_MAX_BYTES))
        nx, ny = (max(1, math.ceil(e / cell)) for e in extent)
        self.origin, self.cell, self.shape = (float(x0), float(y0)), float(cell), (nx, ny)
        self.slot = 3 * n_tri
        self._x0, self._y0, self._cell = x0, y0, cell
        self._front, self._back = front, back
        self._lo_f, self._hi_f = lo[front], hi[front]
        self._n_f = normal[front]
        self._d_f = np.einsum("tk,tk->t", normal[front], corners[front, 0])
        self._margin = 1e-3 * length[front]  # keep triangles within a millimetre of edge-on

    @property
    def n_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    def cell_of(self, x: float, y: float) -> int:
        """The cell holding (x, y), clamped to the grid."""
        nx, ny = self.shape
        i = min(max(int((x - self.origin[0]) / self.cell), 0), nx - 1)
        j = min(max(int((y - self.origin[1]) / self.cell), 0), ny - 1)
        return i * ny + j

    def cell_indices(self, k: int) -> np.ndarray:
        """The uint32 index list of cell ``k`` (computed once)."""
        out = self._lists.get(k)
        if out is not None:
            return out
        if self._front is None:
            out = np.zeros(0, np.uint32)
        else:
            nx, ny = self.shape
            i, j = divmod(k, ny)
            x0, y0, cell, big = self._x0, self._y0, self._cell, 1e9  # big stands for infinity
            centre = np.array([x0 + (i + 0.5) * cell, y0 + (j + 0.5) * cell, self.camera_height])
            box_lo = np.array([x0 + i * cell if i else -big,
                               y0 + j * cell if j else -big, -big])
            box_hi = np.array([x0 + (i + 1) * cell if i < nx - 1 else big,
                               y0 + (j + 1) * cell if j < ny - 1 else big, big])
            n_f = self._n_f
            # the most any camera in the box can be in front of each triangle's plane
            ahead = np.where(n_f > 0, n_f * box_hi, np.where(n_f < 0, n_f * box_lo, 0.0))
            visible = ahead.sum(axis=1) - self._d_f > -self._margin
            gap = np.maximum(self._lo_f[visible] - centre, 0.0)
            gap += np.maximum(centre - self._hi_f[visible], 0.0)
            near_first = np.argsort(np.einsum("tk,tk->t", gap, gap), kind="stable")
            order = np.concatenate([self._front[visible][near_first], self._back])
            out = (order[:, None] * 3 + np.arange(3)).reshape(-1).astype(np.uint32)
        self._lists[k] = out
        return out

    def range(self, x: float, y: float) -> tuple[int, int]:
        """(first index, count) of the draw list of the cell holding (x, y) in an index buffer that
        holds cell k's list at ``k * slot``."""
        k = self.cell_of(x, y)
        return k * self.slot, len(self.cell_indices(k))
