"""Rigid-body helpers on 4x4 homogeneous matrices (float64) and (N, 3) point arrays."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from spherevlad_ros.errors import PointCloudError


def yaw_matrix(yaw: float) -> np.ndarray:
    """4x4 rotation about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def yaw_of(T: np.ndarray) -> float:
    """Heading (radians) of the x axis of pose `T` in the world x-y plane."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def gravity_aligned(T: np.ndarray) -> np.ndarray:
    """Same position as `T`, roll and pitch removed, yaw (heading of the x axis) kept."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PointCloudError(f"pose must be a finite 4x4 matrix, got shape {T.shape}")
    out = yaw_matrix(yaw_of(T))
    out[:3, 3] = T[:3, 3]
    return out


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Points (N, 3) mapped by the 4x4 transform `T`, float32 out (computed in float64)."""
    p = np.asarray(points[:, :3], dtype=np.float64)
    return (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def quaternion_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) unit quaternion of a 3x3 rotation matrix."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return float(x), float(y), float(z), float(w)


def roll_pitch_yaw(T: np.ndarray) -> tuple[float, float, float]:
    """Fixed-axis x-y-z Euler angles (radians) of the rotation of `T`."""
    r, p, y = Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_euler("xyz")
    return float(r), float(p), float(y)


def align_rigid(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 rigid transform (Umeyama, no scale) that best maps points `source` (n, 3) onto `target` (n, 3)."""
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def align_points(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`source` (n, 3) moved by the rigid transform `align_rigid` finds onto `target` (n, 3)."""
    T = align_rigid(source, target)
    return source @ T[:3, :3].T + T[:3, 3]
