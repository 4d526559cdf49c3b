"""Ray casting against a world mesh with Intel Embree (through `embreex`, the engine behind trimesh's fast rays).

Open3D's `RaycastingScene` would do the same job, but its wheel needs libusb at import time and is not usable
here; Embree also measured faster for first-hit queries. All rays of a sweep go to Embree in one call.
"""

from __future__ import annotations

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


class Raycaster:
    """First-hit ray queries against one triangle mesh (vertices (V,3), faces (F,3))."""

    def __init__(self, world, origin: np.ndarray | None = None) -> None:
        vertices = np.asarray(world.vertices, dtype=np.float64)
        faces = np.asarray(world.faces, dtype=np.int64)
        # Cast in a frame centred on the mesh so float32 keeps sub-millimetre precision (or on a given origin, so
        # scenes of different extent give the same bits for the same triangle).
        self.origin = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0)) if origin is None else np.asarray(origin)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(
            scene=self._scene,
            vertices=(vertices - self.origin).astype(np.float32),
            indices=faces.astype(np.int32),
        )
        tri = vertices[faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        self.face_normals = (normals / np.maximum(norm, 1e-12)).astype(np.float32)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the first hit (N,) float64 (inf on a miss) and the face index hit (N,) int64 (-1 on a miss).

        directions must be unit vectors.
        """
        origins = np.asarray(origins, dtype=np.float64)
        if origins.ndim == 2 and origins.strides[0] == 0:  # one origin broadcast to all rays
            o = np.empty(origins.shape, dtype=np.float32)
            o[:] = (origins[0] - self.origin).astype(np.float32)
        else:
            o = np.ascontiguousarray(origins - self.origin, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if o.shape != d.shape or o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        if o.shape[0] == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        res = self._scene.run(o, d, output=1)
        prim = res["primID"].astype(np.int64)
        dist = res["tfar"].astype(np.float64)
        hit = prim >= 0
        dist[~hit] = np.inf
        prim[~hit] = -1
        return dist, prim
