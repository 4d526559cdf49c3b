"""How well an ICP alignment is constrained: the point-to-plane normal matrix, its weakest horizontal direction,
a slide test along that direction, and the covariance of the relative pose that follows from them.

A straight street of facades constrains translation across it and not along it: every facade normal is
perpendicular to the street, so point-to-point fitness stays high wherever ICP stops along the axis. Repeated
facades add a second failure: the alignment is locally well posed but fits again one facade period further on.
`analyse_alignment` measures both on the matched structure points of an accepted ICP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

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
    """Point-to-plane covariance of the relative pose, order x, y, z, roll, pitch, yaw."""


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


def analyse_alignment(
    source: np.ndarray,
    target: np.ndarray,
    tree: cKDTree,
    T: np.ndarray,
    structure: np.ndarray,
    max_correspondence: float,
    dense_source: np.ndarray | None = None,
) -> Degeneracy:
    """Normal matrix, weakest horizontal direction, slide test and covariance of `T` (maps source into target).

    `structure`: mask of the source points above the ground (the points fitness is counted over).
    `dense_source`: the cloud `source` was subsampled from, for the query's normals (default `source`).
    """
    moved = source @ T[:3, :3].T + T[:3, 3]
    dist, idx = tree.query(moved, distance_upper_bound=max_correspondence, workers=1)
    inliers = np.isfinite(dist)
    out = Degeneracy()
    if inliers.sum() < 10:
        return out
    target_normals = _NormalCache(target, tree)
    normals = target_normals[idx[inliers]]
    p = moved[inliers]
    residual = np.einsum("ni,ni->n", p - target[idx[inliers]], normals)
    H = point_to_plane_hessian(p - T[:3, 3], normals)
    sigma2 = max(float(np.sqrt(np.mean(residual**2))), 0.02) ** 2
    cov = sigma2 * np.linalg.pinv(H)
    out.covariance = 0.5 * (cov + cov.T)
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
