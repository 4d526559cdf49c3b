"""The descriptor interface shared by the evaluator and the live pipeline."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from spherevlad_ros.errors import PointCloudError
from spherevlad_ros.model.projection import project_numpy


@runtime_checkable
class Descriptor(Protocol):
    """A global descriptor of a submap (points in its gravity-aligned frame, float32 (N, 3))."""

    name: str
    """Back-end name: "spherevlad++", "spherevlad", "scancontext" or "histogram"."""
    dim: int
    """Length of the flattened descriptor vector."""
    identity: str
    """What makes two descriptors comparable (model sha256, or the Scan Context settings); databases store it."""
    metric: str
    """"l2" when `distance` is the Euclidean distance, so a database's L2 index (numpy or faiss) searches these
    descriptors; otherwise the descriptor's own ("column_shift" for Scan Context), searched with
    `distance_and_yaw`."""
    device: str
    """Where it computes: "cpu", or the torch device of its model ("cuda:0")."""

    def compute(self, points: np.ndarray) -> np.ndarray:
        """Descriptor of one submap, float32 (dim,)."""
        ...

    def compute_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors of several submaps, float32 (B, dim)."""
        ...

    def distance(self, query: np.ndarray, database: np.ndarray) -> np.ndarray:
        """Distance from one descriptor (dim,) to each row of database (M, dim): float64 (M,), smaller is closer."""
        ...

    def distance_matrix(self, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
        """`distance` of many queries (Q, dim) to database (M, dim) at once: float64 (Q, M)."""
        ...

    def distance_and_yaw(self, query: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """`distance`, and per row the yaw (radians) that maps query-frame points into the entry's frame where
        the descriptor resolves one (Scan Context's column shift); None where it does not."""
        ...

    def panorama(self, points: np.ndarray) -> np.ndarray:
        """The spherical panorama float32 (2b, 2b) of a submap that verification reads yaw hypotheses from: a
        SphereVLAD model's own projection, the default projection for the other back ends."""
        ...


def stack_each(descriptor: Descriptor, clouds: Sequence[np.ndarray]) -> np.ndarray:
    """`compute_batch` for a descriptor that encodes one cloud at a time: float32 (B, dim)."""
    if len(clouds) == 0:
        return np.zeros((0, descriptor.dim), dtype=np.float32)
    return np.stack([descriptor.compute(c) for c in clouds])


def default_panorama(points: np.ndarray) -> np.ndarray:
    """`panorama` of a back end without a projection of its own: SphereVLAD's default projection."""
    return project_numpy(points)


def finite_xyz(points: np.ndarray) -> np.ndarray:
    """The finite rows of a cloud's first three columns, float64 (N, 3); PointCloudError unless (N, >=3)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise PointCloudError(f"points must be (N, >=3), got shape {pts.shape}")
    pts = pts[:, :3].astype(np.float64)
    return pts[np.all(np.isfinite(pts), axis=1)]


def l2_distances(query: np.ndarray, database: np.ndarray, dim: int) -> np.ndarray:
    """L2 distance float64 (M,) from query (dim,) to each row of database (M, dim); ValueError on shapes."""
    query = np.asarray(query, dtype=np.float64).reshape(-1)
    database = np.asarray(database, dtype=np.float64)
    if database.ndim != 2 or database.shape[1] != query.shape[0] or query.shape[0] != dim:
        raise ValueError(f"expected query ({dim},) and database (M, {dim}); got {query.shape}, {database.shape}")
    return np.linalg.norm(database - query, axis=1)


def l2_distance_matrix(queries: np.ndarray, database: np.ndarray, dim: int) -> np.ndarray:
    """L2 distances float64 (Q, M) between the rows of queries (Q, dim) and database (M, dim)."""
    rows = np.asarray(queries).reshape(-1, dim)
    if len(rows) == 0:
        return np.zeros((0, len(database)))
    # row by row, not |a|^2 + |b|^2 - 2ab: unit descriptors a few 1e-4 apart must not cancel to noise
    return np.stack([l2_distances(q, database, dim) for q in rows])


class L2Distances:
    """`distance`, `distance_matrix` and `distance_and_yaw` of a back end compared by L2 distance (`metric` "l2",
    no yaw of its own); the class using it sets `dim`."""

    metric = "l2"
    dim: int

    def distance(self, query: np.ndarray, database: np.ndarray) -> np.ndarray:
        """L2 distance float64 (M,) from query (dim,) to each row of database (M, dim)."""
        return l2_distances(query, database, self.dim)

    def distance_matrix(self, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
        """L2 distances float64 (Q, M) of many queries at once."""
        return l2_distance_matrix(queries, database, self.dim)

    def distance_and_yaw(self, query: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, None]:
        """`distance`; no yaw (verification reads it from the panoramas)."""
        return self.distance(query, database), None
