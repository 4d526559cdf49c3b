"""Trajectories out of a replay: TUM files (`evo_ape tum ground_truth.tum optimised.tum -a` reads them) and the
ATE from kiss-icp's metrics (rigid alignment, then the RMSE of positions); only the filtering of poses without
ground truth is ours."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from kiss_icp.metrics import absolute_trajectory_error as _kiss_icp_ate
from scipy.spatial.transform import Rotation


def ate(estimate: np.ndarray, truth: np.ndarray) -> float:
    """ATE (m) of (n, 4, 4) poses against (n, 4, 4) ground truth; poses where either is not finite are left out."""
    est = np.asarray(estimate, np.float64).reshape(-1, 4, 4)
    gt = np.asarray(truth, np.float64).reshape(-1, 4, 4)
    ok = np.isfinite(est).all(axis=(1, 2)) & np.isfinite(gt).all(axis=(1, 2))
    if ok.sum() < 3:
        return float("nan")
    return float(_kiss_icp_ate(gt[ok], est[ok])[1])


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> Path:
    """`stamp x y z qx qy qz qw` per line (TUM RGB-D format); rows with non-finite poses are skipped."""
    rows = []
    for stamp, T in zip(np.asarray(stamps, np.float64), np.asarray(poses, np.float64), strict=True):
        if np.isfinite(stamp) and np.isfinite(T).all():
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            rows.append(f"{stamp:.9f} " + " ".join(f"{v:.9g}" for v in (*T[:3, 3], *q)))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + ("\n" if rows else ""))
    return path
