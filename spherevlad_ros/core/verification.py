"""Geometric verification of a loop candidate: yaw hypotheses from the descriptor, then ICP between the submaps.

The ICP is small_gicp's point-to-plane registration: on the demo's closures it left the relative poses 0.13 m
from the ground truth (median) where a point-to-point ICP over a cKDTree left 0.31 m, at about 1.5 times its
cost (mostly the match submap's normals; bench/verification_icp.py, docs/node.md). Fitness, rmse and the
correspondences the degeneracy analysis and the covariance are built from (spherevlad_ros/core/degeneracy.py)
stay ours, over a scipy cKDTree, so every gate judges the alignment as before.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import small_gicp
from scipy.spatial import cKDTree

from spherevlad_ros.core.config import VerificationConfig
from spherevlad_ros.core.degeneracy import analyse_alignment
from spherevlad_ros.core.geometry import yaw_matrix
from spherevlad_ros.core.submaps import voxel_downsample


@dataclass
class VerificationResult:
    """ICP outcome: `relative_pose` is T_match_query (maps query-submap points into the match submap frame)."""

    accepted: bool
    relative_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    fitness: float = 0.0
    """Fraction of query points with a correspondence closer than the final correspondence distance."""
    rmse: float = math.inf
    """Root mean square distance of those correspondences, metres."""
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6))
    """6x6 covariance of the relative pose, order x, y, z, roll, pitch, yaw (ROS convention)."""
    yaw: float = 0.0
    """The initial yaw hypothesis (radians) ICP converged from."""
    reason: str = ""
    constraint: float = float("nan")
    """Weakest horizontal constraint of the alignment (`Degeneracy.constraint`); NaN when not analysed."""
    ambiguity: float = float("nan")
    """Fitness kept when the alignment slides along that direction (`Degeneracy.ambiguity`)."""


def panorama_yaws(
    query: np.ndarray, match: np.ndarray, count: int = 3, *, azimuth_axis: int = 1, clockwise: bool = True
) -> list[float]:
    """Yaws (radians) that best align two spherical panoramas, best first.

    The panorama columns along `azimuth_axis` sample azimuth uniformly over 2*pi, so a yaw of the sensor is a
    circular shift of the columns; the circular cross-correlation (FFT) scores every shift at once. The yaw
    returned rotates the query submap frame into the match submap frame (the rotation part of T_match_query).
    `clockwise`: the column index grows as the azimuth atan2(y, x) falls (SphereVLAD's projection does).
    """
    q = np.moveaxis(np.asarray(query, dtype=np.float64), azimuth_axis, -1)
    m = np.moveaxis(np.asarray(match, dtype=np.float64), azimuth_axis, -1)
    q = q - q.mean()
    m = m - m.mean()
    width = q.shape[-1]
    # corr[s] = sum_j q[j] * m[j + s]: the query pattern found s columns further along in the match.
    corr = np.fft.irfft(np.conj(np.fft.rfft(q, axis=-1)) * np.fft.rfft(m, axis=-1), n=width, axis=-1)
    corr = corr.reshape(-1, width).sum(axis=0)
    shifts = _peaks(corr, count)
    sign = -1.0 if clockwise else 1.0
    return [_wrap(sign * 2.0 * math.pi * s / width) for s in shifts]


def _peaks(score: np.ndarray, count: int) -> list[int]:
    """Indices of the `count` highest circular local maxima (falling back to the highest values)."""
    is_peak = (score >= np.roll(score, 1)) & (score >= np.roll(score, -1))
    order = [int(i) for i in np.argsort(-score) if is_peak[i]]
    return order[: max(1, count)]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def icp(
    source: np.ndarray,
    target_tree: cKDTree,
    target: np.ndarray,
    initial: np.ndarray,
    max_iter: int,
    max_correspondence: float,
    cache: dict | None = None,
) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Point-to-plane ICP (small_gicp), a pass at 2x `max_correspondence` then one at it; returns
    (T, fitness, rmse, inlier mask), the last three of the final T at `max_correspondence` (`alignment_fit`).

    `cache` (one dict per target) keeps the target's normals and k-d tree between the yaw hypotheses.
    """
    cache = {} if cache is None else cache
    if "small_gicp" not in cache:
        # The clouds come voxelised from prepare_cloud, so small_gicp's own downsampling is not used.
        cloud = small_gicp.PointCloud(np.asarray(target, dtype=np.float64))
        tree = small_gicp.KdTree(cloud, num_threads=1)
        small_gicp.estimate_normals(cloud, tree, num_neighbors=10, num_threads=1)
        cache["small_gicp"] = (cloud, tree)
    cloud, tree = cache["small_gicp"]
    moving = small_gicp.PointCloud(np.asarray(source, dtype=np.float64))
    T = np.asarray(initial, dtype=np.float64)
    # The first pass takes up the bird's-eye overlay's error; much wider (4x) lets point-to-plane slide a facade
    # period along a street (test_closures.py).
    for radius in (2.0 * max_correspondence, max_correspondence):
        result = small_gicp.align(
            cloud,
            moving,
            tree,
            T,
            registration_type="PLANE_ICP",
            max_correspondence_distance=radius,
            num_threads=1,
            max_iterations=max_iter,
        )
        T = np.asarray(result.T_target_source, dtype=np.float64)
    return (T, *alignment_fit(source, target_tree, T, max_correspondence))


def alignment_fit(
    source: np.ndarray, target_tree: cKDTree, T: np.ndarray, max_correspondence: float
) -> tuple[float, float, np.ndarray]:
    """(fitness, rmse, inlier mask) of `source` moved by T against the target at `max_correspondence`."""
    moved = source @ T[:3, :3].T + T[:3, 3]
    dist, _ = target_tree.query(moved, distance_upper_bound=max_correspondence, workers=1)
    inliers = np.isfinite(dist)
    fitness = float(inliers.mean()) if len(source) else 0.0
    rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else math.inf
    return fitness, rmse, inliers


def bev_translation(
    query: np.ndarray, match: np.ndarray, yaw: float, cell: float = 0.5, extent: float = 40.0
) -> tuple[np.ndarray, float]:
    """Translation (x, y) that best overlays the query's bird's-eye occupancy, turned by `yaw`, on the match's.

    ICP from a zero translation slides along a street rather than across a few metres of it; the FFT
    cross-correlation of two occupancy images scores every shift at once (about 7 ms at 0.5 m cells), so ICP
    starts within a cell of the answer. Returns the shift and its score (overlapping cells / the smaller
    image's cells).
    """
    n = round(2.0 * extent / cell)
    R = yaw_matrix(yaw)[:2, :2]

    def image(points: np.ndarray) -> np.ndarray:
        ij = np.floor((points[:, :2] + extent) / cell).astype(np.int64)
        ij = ij[np.all((ij >= 0) & (ij < n), axis=1)]
        img = np.zeros((2 * n, 2 * n))  # zero-padded: the correlation does not wrap around
        img[ij[:, 0], ij[:, 1]] = 1.0
        return img

    q = image(query[:, :2] @ R.T)
    m = image(match)
    corr = np.fft.irfft2(np.conj(np.fft.rfft2(q)) * np.fft.rfft2(m), s=q.shape)
    i, j = np.unravel_index(int(np.argmax(corr)), corr.shape)
    shift = np.array([i if i < n else i - 2 * n, j if j < n else j - 2 * n], dtype=np.float64) * cell
    return shift, float(corr[i, j] / max(1.0, min(q.sum(), m.sum())))


def _passes(result: VerificationResult, cfg: VerificationConfig) -> bool:
    """The acceptance gate: enough of the query's structure matched, closely enough."""
    return result.fitness >= cfg.min_fitness and result.rmse <= cfg.max_icp_rmse


def structure_mask(points: np.ndarray, clearance: float) -> np.ndarray:
    """Points more than `clearance` metres above the ground (a low percentile of z in the gravity-aligned frame).

    Any two places share a flat ground, so fitness counted over ground points accepts wrong matches.
    """
    if len(points) == 0:
        return np.zeros(0, bool)
    ground = float(np.percentile(points[:, 2], 10))
    return points[:, 2] > ground + clearance


def prepare_cloud(points: np.ndarray, config: VerificationConfig | None = None) -> np.ndarray:
    """A submap as verification uses (and the database stores) it: voxel-downsampled float32 (M, 3)."""
    cfg = config or VerificationConfig()
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return voxel_downsample(pts[np.all(np.isfinite(pts), axis=1)], cfg.voxel_size)[:, :3]


def verify(
    query_points: np.ndarray,
    match_points: np.ndarray,
    yaws: Sequence[float],
    config: VerificationConfig | None = None,
) -> VerificationResult:
    """ICP the query submap onto the match submap from each yaw hypothesis; keep the best and gate it.

    Both clouds should come from `prepare_cloud`. Fitness is counted over the query's above-ground points. A
    closure that passes the fit and offset gates is refined point-to-plane; the degeneracy and slide tests and
    the covariance are those of the refined pose (spherevlad_ros/core/degeneracy.py).
    """
    cfg = config or VerificationConfig()
    src = np.asarray(query_points, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(match_points, dtype=np.float64).reshape(-1, 3)
    if len(src) < 20 or len(dst) < 20:
        return VerificationResult(False, reason="too few points for ICP")
    if len(src) > cfg.max_points:
        src = src[np.random.default_rng(0).choice(len(src), cfg.max_points, replace=False)]
    structure = structure_mask(src, cfg.ground_clearance)
    if structure.sum() < 20:
        return VerificationResult(False, reason="no structure above the ground to verify against")
    tree = cKDTree(dst)
    best: VerificationResult | None = None
    dst_structure = dst[structure_mask(dst, cfg.ground_clearance)]
    hypotheses = []
    for yaw in list(yaws)[: max(1, cfg.yaw_candidates)] or [0.0]:
        initial = yaw_matrix(float(yaw))
        initial[:2, 3], score = bev_translation(src[structure], dst_structure, float(yaw))
        hypotheses.append((score, float(yaw), initial))
    overlap = max(h[0] for h in hypotheses)
    if overlap < cfg.min_overlap:
        return VerificationResult(False, reason=f"bird's-eye overlap {overlap:.2f} below {cfg.min_overlap:g}")
    # Best overlay first; the first hypothesis that passes the gate ends the search (one ICP for most loops).
    cache: dict = {}
    for _, yaw, initial in sorted(hypotheses, key=lambda h: -h[0]):
        if best is not None and _passes(best, cfg):
            break
        T, _, rmse, inliers = icp(src, tree, dst, initial, cfg.icp_max_iter, cfg.max_correspondence, cache)
        if not np.all(np.isfinite(T)):
            continue
        fitness = float(inliers[structure].mean())
        if best is None or (fitness, -rmse) > (best.fitness, -best.rmse):
            best = VerificationResult(False, T, fitness, rmse, yaw=float(yaw))
    if best is None:
        return VerificationResult(False, reason="ICP diverged")
    best.accepted = _passes(best, cfg)
    if not best.accepted:
        best.reason = f"fitness {best.fitness:.2f} / rmse {best.rmse:.2f} m outside the gate"
        return best
    offset = float(np.hypot(*best.relative_pose[:2, 3]))
    if cfg.max_offset > 0 and offset > cfg.max_offset:
        best.accepted = False
        best.reason = f"submaps {offset:.1f} m apart, more than {cfg.max_offset:g}"
        return best
    shape = analyse_alignment(
        src, dst, tree, best.relative_pose, structure, cfg.max_correspondence, query_points, cfg.voxel_size
    )
    if shape.pose is not None:
        best.relative_pose = shape.pose
    best.covariance, best.constraint, best.ambiguity = shape.covariance, shape.constraint, shape.ambiguity
    if shape.constraint < cfg.min_constraint:
        best.accepted = False
        best.reason = f"degenerate: weakest horizontal constraint {shape.constraint:.3f} below {cfg.min_constraint:g}"
    elif cfg.max_ambiguity > 0 and shape.ambiguity >= cfg.max_ambiguity:
        best.accepted = False
        best.reason = (
            f"ambiguous: {shape.ambiguity:.2f} of the fitness {shape.ambiguous_offset:+.0f} m along the weakest axis"
        )
    return best
