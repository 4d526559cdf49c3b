"""How well an ICP alignment is constrained: the point-to-plane normal matrix, its weakest horizontal direction,
a slide test along that direction, and the covariance of the relative pose that follows from them.

A straight street of facades constrains translation across it and not along it: every facade normal is
perpendicular to the street, so point-to-point fitness stays high wherever ICP stops along the axis. Repeated
facades add a second failure: the alignment is locally well posed but fits again one facade period further on.
`analyse_alignment` measures both on the matched structure points of an accepted ICP.

It first refines that ICP with point-to-plane steps. Point-to-point ICP between two voxel-downsampled clouds is
biased toward the relative poses that line up the two voxel grids: on the simulated demo drive, closures landed
0.2-0.3 m off the truth, snapped toward multiples of the 0.8 m voxel. A voxel centroid still lies on its surface,
so the point-to-plane residual has no such bias (0.23 -> 0.05 m of lateral error on those closures).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

DEGENERATE = 0.04
"""Below this `Degeneracy.constraint` the weakest horizontal direction counts as unobservable..."""
UNOBSERVABLE_SIGMA = 10.0
"""...and the covariance gets this standard deviation (m) along it (the point-to-plane normal matrix alone,
with every point counted as independent, claims centimetres even there)."""
SLIDE_OFFSETS = np.r_[-np.arange(12.0, 1.5, -1.0), np.arange(2.0, 12.5, 1.0)]
"""Offsets (m) along the weakest direction at which the slide test re-counts the fitness."""


@dataclass
class Degeneracy:
    """What the normal matrix and the slide test say about one alignment."""

    constraint: float = 0.0
    """Smallest eigenvalue of the horizontal translation block of sum(n n^T) / N over the matched structure
    points: the fraction of their normal energy along the weakest horizontal direction (0 .. 0.5)."""
    weak_axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0]))
    """Unit (x, y) of that direction in the match submap frame."""
    ambiguity: float = 0.0
    """Fitness of the query points facing the weak axis, best slid offset / the alignment (about 1 for repeated
    facades, 1 when no point faces that axis at all)."""
    ambiguous_offset: float = 0.0
    """The offset (m) of that best slid fitness."""
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e3)
    """Covariance of the relative pose, order x, y, z, roll, pitch, yaw (see `alignment_covariance`)."""
    pose: np.ndarray | None = None
    """The point-to-plane refinement of the ICP pose that the figures above describe (None: too few matches)."""


def estimate_normals(points: np.ndarray, tree: cKDTree, centres: np.ndarray, k: int = 10) -> np.ndarray:
    """Unit normals (n, 3) of `points` around each of `centres` from the PCA of its k nearest neighbours."""
    k = min(k, len(points))
    if k < 3 or len(centres) == 0:
        return np.tile([0.0, 0.0, 1.0], (len(centres), 1))
    _, idx = tree.query(centres, k=k, workers=1)
    nb = points[idx]
    nb = nb - nb.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


def point_to_plane_hessian(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """sum J^T J of point-to-plane residuals n.(R p + t - q), order x, y, z, roll, pitch, yaw (small angles)."""
    J = np.concatenate([normals, np.cross(points, normals)], axis=1)
    return J.T @ J


def _matches(
    source: np.ndarray, target: np.ndarray, tree: cKDTree, normals: _NormalCache, T: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(inlier mask, moved inlier points, their target normals, point-to-plane residuals) of `T`."""
    moved = source @ T[:3, :3].T + T[:3, 3]
    dist, idx = tree.query(moved, distance_upper_bound=radius, workers=1)
    inliers = np.isfinite(dist)
    n = normals[idx[inliers]]
    p = moved[inliers]
    return inliers, p, n, np.einsum("ni,ni->n", p - target[idx[inliers]], n)


def refine_point_to_plane(
    source: np.ndarray,
    target: np.ndarray,
    tree: cKDTree,
    T: np.ndarray,
    max_correspondence: float,
    normals: _NormalCache | None = None,
    iterations: int = 10,
) -> np.ndarray:
    """`T` (maps source into target) refined by Gauss-Newton steps on the point-to-plane residuals.

    The steps are damped by a small fraction of the normal matrix's trace, so a direction that no normal
    constrains (a corridor's axis) stays where ICP left it. Returns `T` unchanged when fewer than 10 points match.
    """
    normals = normals if normals is not None else _NormalCache(target, tree)
    T = np.asarray(T, dtype=np.float64).copy()
    for _ in range(iterations):
        inliers, p, n, residual = _matches(source, target, tree, normals, T, max_correspondence)
        if inliers.sum() < 10:
            break
        J = np.concatenate([n, np.cross(p - T[:3, 3], n)], axis=1)  # x, y, z, then rotation about the origin
        H = J.T @ J
        step = -np.linalg.solve(H + 1e-6 * np.trace(H) * np.eye(6), J.T @ residual)
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(step[3:]).as_matrix()
        delta[:3, 3] = step[:3]
        T = delta @ T
        if np.linalg.norm(step[:3]) < 1e-4 and np.linalg.norm(step[3:]) < 1e-5:
            break
    return T


def alignment_covariance(
    points: np.ndarray, normals: np.ndarray, residual: np.ndarray, resolution: float
) -> np.ndarray:
    """Covariance (x, y, z, roll, pitch, yaw) of an alignment from its matched points (relative to the rotation
    centre), their target normals and point-to-plane residuals, for clouds sampled at `resolution` metres.

    Two terms. The point-to-plane term, residual variance times the inverse normal matrix, treats every point as
    an independent measurement: with thousands of points it claims about 1 cm. But neighbouring voxel centroids
    are not independent: each locates its surface only to within its voxel, and the two clouds' voxel grids are
    offset by the same (unknown) amount everywhere, so that error does not average out over points. The
    resolution term adds it once for the whole alignment: resolution^2 / 12 (a uniform error over one voxel) on
    each translation axis, and that over the matched points' rms horizontal lever arm squared on each rotation.
    """
    H = point_to_plane_hessian(points, normals)
    sigma2 = max(float(np.sqrt(np.mean(residual**2))), 0.02) ** 2
    cov = sigma2 * np.linalg.pinv(H)
    cov = 0.5 * (cov + cov.T)
    if resolution > 0:
        quantisation = resolution**2 / 12.0
        lever2 = max(float(np.mean(np.sum(points[:, :2] ** 2, axis=1))), 1.0)
        cov += np.diag([quantisation] * 3 + [quantisation / lever2] * 3)
    return cov


def analyse_alignment(
    source: np.ndarray,
    target: np.ndarray,
    tree: cKDTree,
    T: np.ndarray,
    structure: np.ndarray,
    max_correspondence: float,
    dense_source: np.ndarray | None = None,
    resolution: float = 0.0,
) -> Degeneracy:
    """Point-to-plane refinement of `T` (maps source into target), then at the refined pose (`Degeneracy.pose`):
    normal matrix, weakest horizontal direction, slide test and covariance.

    `structure`: mask of the source points above the ground (the points fitness is counted over).
    `dense_source`: the cloud `source` was subsampled from, for the query's normals (default `source`).
    `resolution`: the voxel size the clouds were downsampled to (`alignment_covariance`).
    """
    out = Degeneracy()
    target_normals = _NormalCache(target, tree)
    T = refine_point_to_plane(source, target, tree, T, max_correspondence, target_normals)
    inliers, p, normals, residual = _matches(source, target, tree, target_normals, T, max_correspondence)
    if inliers.sum() < 10:
        return out
    out.pose = T
    out.covariance = alignment_covariance(p - T[:3, 3], normals, residual, resolution)
    upright = structure[inliers]
    if upright.sum() < 10:
        return out
    n_xy = normals[upright, :2]
    values, vectors = np.linalg.eigh(n_xy.T @ n_xy / len(n_xy))
    out.constraint = float(values[0])
    out.weak_axis = vectors[:, 0]
    if out.constraint < DEGENERATE:
        _inflate(out, UNOBSERVABLE_SIGMA)
    # The slide test counts the query's structure points whose surface faces the weak axis (facade reliefs,
    # poles, car ends, trunks) and that land on a surface facing it too: the points that can tell one offset
    # along the axis from another. A facade plane parallel to the axis matches at every offset and says nothing.
    src = source[structure]
    axis = np.r_[out.weak_axis, 0.0]
    dense = source if dense_source is None else np.asarray(dense_source, dtype=np.float64).reshape(-1, 3)
    facing = np.abs(estimate_normals(dense, cKDTree(dense), src) @ T[:3, :3].T @ axis) >= 0.5
    if facing.sum() < 10:
        out.ambiguity = 1.0
        return out
    probe = src[facing] @ T[:3, :3].T + T[:3, 3]
    offsets = np.r_[0.0, SLIDE_OFFSETS]
    _, hits = tree.query(
        (probe[None] + offsets[:, None, None] * axis).reshape(-1, 3), distance_upper_bound=max_correspondence, workers=1
    )
    found = hits < len(target)
    faces = np.zeros(hits.shape, bool)
    faces[found] = np.abs(target_normals[hits[found]] @ axis) >= 0.5
    fits = faces.reshape(len(offsets), -1).mean(axis=1)
    k = int(np.argmax(fits[1:]))
    out.ambiguity = float(fits[1 + k] / max(fits[0], 1e-9))
    out.ambiguous_offset = float(SLIDE_OFFSETS[k])
    if out.ambiguity >= 0.9:  # fits as well one offset further: that offset is a standard deviation
        _inflate(out, abs(out.ambiguous_offset))
    return out


class _NormalCache:
    """Normals of a cloud's points, each estimated once, on first use (`cache[indices]`)."""

    def __init__(self, points: np.ndarray, tree: cKDTree) -> None:
        self.points, self.tree = points, tree
        self.normals = np.full((len(points), 3), np.nan)

    def __getitem__(self, indices: np.ndarray) -> np.ndarray:
        missing = np.unique(indices[np.isnan(self.normals[indices, 0])])
        if len(missing):
            self.normals[missing] = estimate_normals(self.points, self.tree, self.points[missing])
        return self.normals[indices]


def _inflate(out: Degeneracy, sigma: float) -> None:
    """Add `sigma`^2 of variance along the weak horizontal axis (at least what is there already)."""
    u = np.r_[out.weak_axis, 0.0]
    out.covariance[:3, :3] += max(sigma**2 - float(u @ out.covariance[:3, :3] @ u), 0.0) * np.outer(u, u)


def horizontal_sigma(covariance: np.ndarray) -> float:
    """Largest horizontal standard deviation (m) of a ROS-order 6x6 covariance."""
    cov = np.asarray(covariance, dtype=np.float64).reshape(6, 6)[:2, :2]
    return math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T))[-1]), 0.0))
