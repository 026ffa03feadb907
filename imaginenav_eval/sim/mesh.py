"""The scene's triangle mesh: non-indexed triangles with material, instance and UV per vertex.

World frame: x, y on the floor (metres), z up; the floor is at z = 0. Every three consecutive
vertices form one triangle, wound counter-clockwise when seen from outside (the side its normal
points to), so back-face culling is valid. Per vertex:

    positions  float32 (N, 3)
    normals    float32 (N, 3)
    uvs        float32 (N, 2)   texture coordinates already divided by the material's tile size
    material   int32   (N,)     layer of :attr:`SceneMesh.textures`
    instance   int32   (N,)     0 = structure (floor, walls, ceiling); k >= 1 = object instance k

``textures`` is a (L, S, S, 3) uint8 stack, one layer per material, tiled (wrap-around) in UV.
``export_glb`` writes the mesh with one textured primitive per material (trimesh).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

# The six faces of an axis-aligned box: (axis, sign) and the two in-plane axes used for UVs.
_FACES = {
    "-x": (0, -1.0),
    "+x": (0, +1.0),
    "-y": (1, -1.0),
    "+y": (1, +1.0),
    "-z": (2, -1.0),
    "+z": (2, +1.0),
}
ALL_FACES = tuple(_FACES)


def _face_layout(name):
    """For face ``name`` of a box: which corner components come from ``hi`` (else ``lo``), as a
    (4 corners, 3 axes) bool array with the corners counter-clockwise seen from outside, the
    normal, and the two corner components that become (u, v)."""
    axis, sign = _FACES[name]
    a, b = [i for i in range(3) if i != axis]
    if axis == 2:
        a, b = 0, 1
    pts2 = [(False, False), (True, False), (True, True), (False, True)]  # (a from hi?, b from hi?)
    # orientation check: (e_a x e_b) points along +axis for (a, b) cyclic order
    cyc = (a, b) in ((0, 1), (1, 2), (2, 0))
    if (sign > 0) != cyc:
        pts2 = pts2[::-1]
    sel = np.zeros((4, 3), bool)
    for k, (ha, hb) in enumerate(pts2):
        sel[k, axis] = sign > 0
        sel[k, a] = ha
        sel[k, b] = hb
    normal = [0.0, 0.0, 0.0]
    normal[axis] = sign
    # texture axes: horizontal along the face, vertical = z for walls
    uv = (0, 1) if axis == 2 else ((1 if axis == 0 else 0), 2)
    return sel, normal, uv


_FACE_INDEX = {name: i for i, name in enumerate(_FACES)}
_LAYOUTS = [_face_layout(name) for name in _FACES]
_FACE_SELECT = np.stack([lay[0] for lay in _LAYOUTS])  # (6, 4, 3)
_FACE_NORMAL = np.asarray([lay[1] for lay in _LAYOUTS], np.float32)  # (6, 3)
_FACE_UV = np.asarray([lay[2] for lay in _LAYOUTS], np.int64)  # (6, 2)
_QUAD_TRIANGLES = [0, 1, 2, 0, 2, 3]


class MeshBuilder:
    """Accumulates quads/boxes, then :meth:`build` gives a :class:`SceneMesh`.

    Boxes are kept as numbers and turned into triangles in one vectorised pass (at :meth:`build`,
    or before the next :meth:`add_quad`, so the triangle order is the order of the calls).
    """

    def __init__(self) -> None:
        self._pos: list[np.ndarray] = []
        self._nrm: list[np.ndarray] = []
        self._uv: list[np.ndarray] = []
        self._mat: list[np.ndarray] = []
        self._inst: list[np.ndarray] = []
        self._faces: list[tuple] = []  # pending box faces: (lo, hi, face index, material, instance, tile)

    def add_quad(self, corners, normal, uv, material: int, instance: int = 0) -> None:
        """Add a planar quad (4 corners, counter-clockwise seen from ``normal``) as 2 triangles."""
        self._flush_boxes()
        c = np.asarray(corners, dtype=np.float32)
        u = np.asarray(uv, dtype=np.float32)
        idx = _QUAD_TRIANGLES
        self._pos.append(c[idx])
        self._nrm.append(np.repeat(np.asarray(normal, np.float32)[None], 6, axis=0))
        self._uv.append(u[idx])
        self._mat.append(np.full(6, material, np.int32))
        self._inst.append(np.full(6, instance, np.int32))

    def add_box(
        self,
        lo,
        hi,
        material: int,
        instance: int = 0,
        faces=ALL_FACES,
        tile: float = 1.0,
    ) -> None:
        """Add an axis-aligned box from corner ``lo`` to ``hi`` with outward-facing quads.

        ``faces`` picks which of ``-x +x -y +y -z +z`` to emit (skip hidden ones to save
        triangles). UVs are world coordinates in the face plane divided by ``tile`` metres.
        """
        lo = tuple(float(v) for v in lo)
        hi = tuple(float(v) for v in hi)
        if hi[0] <= lo[0] or hi[1] <= lo[1] or hi[2] <= lo[2]:
            return
        tile = float(tile)
        for name in faces:
            self._faces.append((lo, hi, _FACE_INDEX[name], material, instance, tile))

    def _flush_boxes(self) -> None:
        """Turn the pending box faces into triangles (the arithmetic of one quad per face, vectorised:
        corners from ``lo``/``hi`` in float64, UVs = corner / tile, then float32)."""
        if not self._faces:
            return
        lo, hi, face, material, instance, tile = zip(*self._faces)
        self._faces = []
        face = np.asarray(face, np.int64)
        lo = np.asarray(lo, np.float64)[:, None, :]
        hi = np.asarray(hi, np.float64)[:, None, :]
        corners = np.where(_FACE_SELECT[face], hi, lo)  # (F, 4, 3)
        uv = np.take_along_axis(corners, _FACE_UV[face][:, None, :], axis=2)  # (F, 4, 2)
        uv = uv / np.asarray(tile, np.float64)[:, None, None]
        n = len(face)
        self._pos.append(corners[:, _QUAD_TRIANGLES].astype(np.float32).reshape(n * 6, 3))
        self._nrm.append(np.repeat(_FACE_NORMAL[face], 6, axis=0))
        self._uv.append(uv[:, _QUAD_TRIANGLES].astype(np.float32).reshape(n * 6, 2))
        self._mat.append(np.repeat(np.asarray(material, np.int32), 6))
        self._inst.append(np.repeat(np.asarray(instance, np.int32), 6))

    def build(self, textures: np.ndarray, material_names, instances) -> "SceneMesh":
        self._flush_boxes()

        def cat(parts, shape, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)

        return SceneMesh(
            positions=cat(self._pos, (0, 3), np.float32),
            normals=cat(self._nrm, (0, 3), np.float32),
            uvs=cat(self._uv, (0, 2), np.float32),
            material=cat(self._mat, (0,), np.int32),
            instance=cat(self._inst, (0,), np.int32),
            textures=np.ascontiguousarray(textures, dtype=np.uint8),
            material_names=list(material_names),
            instances=list(instances),
        )


@dataclasses.dataclass
class SceneMesh:
    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    material: np.ndarray
    instance: np.ndarray
    textures: np.ndarray
    material_names: list
    # instances[k] describes instance id k (index 0 is the structure): dicts with at least
    # "id", "category" (or "structure") and "category_index"
    instances: list

    @property
    def num_triangles(self) -> int:
        return int(len(self.positions) // 3)

    def instance_to_category(self) -> np.ndarray:
        """Lookup table: category index (0 = none / structure) for each instance id."""
        lut = np.zeros(len(self.instances), np.int32)
        for inst in self.instances:
            lut[int(inst["id"])] = int(inst.get("category_index", 0))
        return lut

    def to_trimesh_scene(self):
        import trimesh
        from PIL import Image

        scene = trimesh.Scene()
        for m, name in enumerate(self.material_names):
            sel = self.material == m
            if not sel.any():
                continue
            verts = self.positions[sel].astype(np.float64)
            # glTF is y-up: rotate z-up world to y-up (x, z, -y)
            verts = np.stack([verts[:, 0], verts[:, 2], -verts[:, 1]], axis=1)
            faces = np.arange(len(verts)).reshape(-1, 3)
            uv = self.uvs[sel].astype(np.float64)
            image = Image.fromarray(self.textures[m])
            visual = trimesh.visual.TextureVisuals(
                uv=uv,
                material=trimesh.visual.material.PBRMaterial(
                    name=name, baseColorTexture=image, metallicFactor=0.0, roughnessFactor=1.0
                ),
            )
            tm = trimesh.Trimesh(vertices=verts, faces=faces, visual=visual, process=False)
            scene.add_geometry(tm, node_name=name, geom_name=name)
        return scene

    def export_glb(self, path) -> Path:
        """Write the mesh as a binary glTF (.glb), y up as glTF requires."""
        path = Path(path)
        data = self.to_trimesh_scene().export(file_type="glb")
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
        return path
