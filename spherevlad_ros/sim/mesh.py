"""Vectorised triangle-mesh building blocks for the procedural world (boxes, prisms, blobs, height fields).

Every `add_*` call appends many instances of one primitive at once; each face carries a material id and a
reflectivity so the renderer can look both up by the face a ray hit.
"""

from __future__ import annotations

import numpy as np
import trimesh

_BOX_V = np.array(
    [[x, y, z] for z in (0.0, 1.0) for y in (-0.5, 0.5) for x in (-0.5, 0.5)],
    dtype=np.float64,
)
_BOX_F = np.array(
    [
        [0, 2, 1], [1, 2, 3],  # bottom
        [4, 5, 6], [5, 7, 6],  # top
        [0, 1, 4], [1, 5, 4],  # -y
        [2, 6, 3], [3, 6, 7],  # +y
        [0, 4, 2], [2, 4, 6],  # -x
        [1, 3, 5], [3, 7, 5],  # +x
    ],
    dtype=np.int64,
)  # fmt: skip
# Gable roof: rectangle base at z=0, ridge along x at z=1.
_PRISM_V = np.array(
    [[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0], [-0.5, 0, 1], [0.5, 0, 1]], dtype=np.float64
)
_PRISM_F = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5], [0, 3, 2], [0, 2, 1]])
_ICO = trimesh.creation.icosphere(subdivisions=1)
_BLOB_V = np.asarray(_ICO.vertices, dtype=np.float64)
_BLOB_F = np.asarray(_ICO.faces, dtype=np.int64)


class MeshBuilder:
    """Collects instanced primitives into one mesh with per-face material and reflectivity."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._mat: list[np.ndarray] = []
        self._refl: list[np.ndarray] = []
        self._count = 0

    @property
    def n_faces(self) -> int:
        """Faces added so far."""
        return int(sum(len(f) for f in self._faces))

    def _add(
        self, template_v: np.ndarray, template_f: np.ndarray, verts: np.ndarray, material: int, refl: np.ndarray
    ) -> None:
        n = verts.shape[0]
        if n == 0:
            return
        nv = template_v.shape[0]
        offsets = self._count + nv * np.arange(n, dtype=np.int64)
        faces = template_f[None, :, :] + offsets[:, None, None]
        self._verts.append(verts.reshape(-1, 3))
        self._faces.append(faces.reshape(-1, 3))
        nf = template_f.shape[0]
        self._mat.append(np.full(n * nf, material, dtype=np.uint8))
        self._refl.append(np.repeat(np.broadcast_to(np.asarray(refl, np.float32), (n,)), nf))
        self._count += n * nv

    @staticmethod
    def _place(
        template: np.ndarray, base: np.ndarray, size: np.ndarray, yaw: np.ndarray, jitter: np.ndarray | None = None
    ) -> np.ndarray:
        local = template[None, :, :] * size[:, None, :]
        if jitter is not None:
            local = local + jitter
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return np.stack([x, y, local[..., 2]], axis=-1) + base[:, None, :]

    def _add_oriented(self, v: np.ndarray, f: np.ndarray, base, size, yaw, material: int, refl) -> None:
        base, size = np.atleast_2d(base).astype(np.float64), np.atleast_2d(size).astype(np.float64)
        yaw = np.broadcast_to(np.asarray(yaw, np.float64), (base.shape[0],))
        self._add(v, f, self._place(v, base, size, yaw), material, refl)

    def add_boxes(self, base: np.ndarray, size: np.ndarray, yaw: np.ndarray, material: int, refl) -> None:
        """Oriented boxes: base (n,3) is the centre of the bottom face, size (n,3) = length, width, height."""
        self._add_oriented(_BOX_V, _BOX_F, base, size, yaw, material, refl)

    def add_prisms(self, base: np.ndarray, size: np.ndarray, yaw: np.ndarray, material: int, refl) -> None:
        """Gable roofs: a rectangle (size x, y) at base with a ridge along local x at height size z."""
        self._add_oriented(_PRISM_V, _PRISM_F, base, size, yaw, material, refl)

    def add_blobs(self, centre: np.ndarray, radii: np.ndarray, rng: np.random.Generator, material: int, refl) -> None:
        """Irregular ellipsoids (tree crowns, bushes): an icosphere scaled by radii (n,3) with vertex jitter."""
        centre, radii = np.atleast_2d(centre).astype(np.float64), np.atleast_2d(radii).astype(np.float64)
        n = centre.shape[0]
        jitter = rng.normal(0.0, 0.12, (n, _BLOB_V.shape[0], 1)) * _BLOB_V[None] * radii[:, None, :]
        yaw = rng.uniform(0, 2 * np.pi, n)
        self._add(_BLOB_V, _BLOB_F, self._place(_BLOB_V, centre, radii, yaw, jitter), material, refl)

    def add_grid(self, xs: np.ndarray, ys: np.ndarray, z: np.ndarray, material: np.ndarray, refl: np.ndarray) -> None:
        """A height field: z (len(ys), len(xs)); material and refl per cell (len(ys)-1, len(xs)-1), two faces each."""
        gx, gy = np.meshgrid(xs, ys)
        verts = np.stack([gx, gy, z], axis=-1).reshape(-1, 3)
        nx = len(xs)
        i = np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]
        a, b, c, d = i, i + 1, i + nx, i + nx + 1
        faces = np.stack([np.stack([a, b, d], -1), np.stack([a, d, c], -1)], axis=2).reshape(-1, 3)
        self._verts.append(verts)
        self._faces.append(faces + self._count)
        self._mat.append(np.repeat(material.reshape(-1).astype(np.uint8), 2))
        self._refl.append(np.repeat(refl.reshape(-1).astype(np.float32), 2))
        self._count += verts.shape[0]

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (V,3) float32, faces (F,3) int32, material (F,) uint8, reflectivity (F,) float32)."""
        return (
            np.concatenate(self._verts).astype(np.float32),
            np.concatenate(self._faces).astype(np.int32),
            np.concatenate(self._mat),
            np.concatenate(self._refl),
        )
