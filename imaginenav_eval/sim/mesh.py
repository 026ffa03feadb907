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


class MeshBuilder:
    """Accumulates quads/boxes, then :meth:`build` gives a :class:`SceneMesh`."""

    def __init__(self) -> None:
        self._pos: list[np.ndarray] = []
        self._nrm: list[np.ndarray] = []
        self._uv: list[np.ndarray] = []
        self._mat: list[np.ndarray] = []
        self._inst: list[np.ndarray] = []

    def add_quad(self, corners, normal, uv, material: int, instance: int = 0) -> None:
        """Add a planar quad (4 corners, counter-clockwise seen from ``normal``) as 2 triangles."""
        c = np.asarray(corners, dtype=np.float32)
        u = np.asarray(uv, dtype=np.float32)
        idx = [0, 1, 2, 0, 2, 3]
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
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        if np.any(hi <= lo):
            return
        for name in faces:
            axis, sign = _FACES[name]
            a, b = [i for i in range(3) if i != axis]
            if axis == 2:
                a, b = 0, 1
            d = hi[axis] if sign > 0 else lo[axis]
            # corners ordered counter-clockwise seen from the outside
            pts2 = [(lo[a], lo[b]), (hi[a], lo[b]), (hi[a], hi[b]), (lo[a], hi[b])]
            # orientation check: (e_a x e_b) points along +axis for (a, b) cyclic order
            cyc = (a, b) in ((0, 1), (1, 2), (2, 0))
            if (sign > 0) != cyc:
                pts2 = pts2[::-1]
            corners = []
            for pa, pb in pts2:
                p = [0.0, 0.0, 0.0]
                p[axis] = d
                p[a] = pa
                p[b] = pb
                corners.append(p)
            normal = [0.0, 0.0, 0.0]
            normal[axis] = sign
            # texture axes: horizontal along the face, vertical = z for walls
            if axis == 2:
                uv = [(p[0] / tile, p[1] / tile) for p in corners]
            else:
                h = 1 if axis == 0 else 0
                uv = [(p[h] / tile, p[2] / tile) for p in corners]
            self.add_quad(corners, normal, uv, material, instance)

    def build(self, textures: np.ndarray, material_names, instances) -> "SceneMesh":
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
