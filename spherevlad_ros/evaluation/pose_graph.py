"""A SLAM back end consuming the loop closures: a GTSAM pose graph of the submap key poses.

Nodes are the submaps' key poses from KISS-ICP odometry; consecutive nodes are joined by their odometry
relative pose, each verified loop closure adds a robust (GNC, Huber or Cauchy) between factor with the ICP
relative pose and covariance. `absolute_trajectory_error` measures the result against ground truth after a
rigid alignment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from spherevlad_ros.core.geometry import align_points

POSE_GRAPH_KERNELS = ("gnc", "huber", "cauchy")


@dataclass
class LoopConstraint:
    """T_match_query between node `match` and node `query` (indices into the pose list), covariance x,y,z,r,p,y."""

    match: int
    query: int
    relative_pose: np.ndarray
    covariance: np.ndarray


def _gtsam_covariance(cov_xyzrpy: np.ndarray, min_sigma_t: float, min_sigma_r: float) -> np.ndarray:
    """ROS-order 6x6 covariance -> GTSAM Pose3 order (rotation first), with floors on the sigmas."""
    cov = np.asarray(cov_xyzrpy, dtype=np.float64).reshape(6, 6)
    if not np.all(np.isfinite(cov)):
        cov = np.eye(6)
    order = [3, 4, 5, 0, 1, 2]
    out = cov[np.ix_(order, order)]
    floors = np.array([min_sigma_r] * 3 + [min_sigma_t] * 3) ** 2
    out = 0.5 * (out + out.T) + np.diag(floors)
    return out


def optimise_pose_graph(
    poses: Sequence[np.ndarray],
    loops: Sequence[LoopConstraint],
    *,
    odometry_sigma_t: float = 0.05,
    odometry_sigma_r: float = 0.005,
    loop_min_sigma_t: float = 0.1,
    loop_min_sigma_r: float = 0.01,
    robust: bool = True,
    kernel: str = "gnc",
) -> np.ndarray:
    """Optimised (n, 4, 4) poses: odometry chain + loop closures, first node fixed.

    Odometry sigmas are per metre of travel between consecutive nodes (plus a small constant). With `robust`,
    the loop factors get `kernel`: "gnc" (default: graduated non-convexity with a truncated quadratic and the
    odometry as known inliers, so closures that disagree with the rest get zero weight), "huber" (linear beyond
    1.345 sigma: a large error still pulls) or "cauchy" (a wrong closure's pull fades with its error, but so does
    a right one's when the drift is large).
    """
    if kernel not in POSE_GRAPH_KERNELS:
        raise ValueError(f"kernel must be one of {POSE_GRAPH_KERNELS}, got {kernel!r}")
    import gtsam  # the optional SLAM back end of this example

    poses = [np.asarray(p, dtype=np.float64) for p in poses]
    n = len(poses)
    if n == 0:
        return np.zeros((0, 4, 4))
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-6))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(poses[0]), prior))
    for i, pose in enumerate(poses):
        initial.insert(i, gtsam.Pose3(pose))
        if i == 0:
            continue
        rel = np.linalg.inv(poses[i - 1]) @ pose
        step = float(np.linalg.norm(rel[:3, 3]))
        sigmas = np.r_[np.full(3, odometry_sigma_r * step + 1e-3), np.full(3, odometry_sigma_t * step + 1e-2)]
        graph.add(gtsam.BetweenFactorPose3(i - 1, i, gtsam.Pose3(rel), gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
    for loop in loops:
        if not (0 <= loop.match < n and 0 <= loop.query < n) or loop.match == loop.query:
            continue
        noise = gtsam.noiseModel.Gaussian.Covariance(
            _gtsam_covariance(loop.covariance, loop_min_sigma_t, loop_min_sigma_r)
        )
        if robust and kernel != "gnc":
            estimator = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}
            noise = gtsam.noiseModel.Robust.Create(estimator[kernel].Create(1.345 if kernel == "huber" else 1.0), noise)
        graph.add(gtsam.BetweenFactorPose3(loop.match, loop.query, gtsam.Pose3(loop.relative_pose), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    if robust and kernel == "gnc" and graph.size() > n:
        gnc = gtsam.GncLMParams(params)
        gnc.setLossType(gtsam.GncLossType.TLS)
        gnc.setKnownInliers(list(range(n)))  # the prior and the odometry chain
        optimizer = gtsam.GncLMOptimizer(graph, initial, gnc)
        optimizer.setInlierCostThresholdsAtProbability(0.99)  # a closure within its 99 % ellipsoid is an inlier
        result = optimizer.optimize()
    else:
        result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return np.stack([result.atPose3(i).matrix() for i in range(n)])


def absolute_trajectory_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMSE (metres) of positions after the best rigid alignment of `estimate` onto `truth` (both (n,4,4) or (n,3))."""
    est = np.asarray(estimate, np.float64)
    gt = np.asarray(truth, np.float64)
    est = est[:, :3, 3] if est.ndim == 3 else est
    gt = gt[:, :3, 3] if gt.ndim == 3 else gt
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(gt), axis=1)
    est, gt = est[ok], gt[ok]
    if len(est) < 3:
        return float("nan")
    moved = align_points(est, gt)
    return float(np.sqrt(np.mean(np.sum((moved - gt) ** 2, axis=1))))
