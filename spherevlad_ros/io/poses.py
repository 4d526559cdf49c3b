"""Pose files: KITTI (12 numbers a line, row-major 3x4) and TUM (`stamp tx ty tz qx qy qz qw`), and pose
interpolation at scan stamps."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from spherevlad_ros.errors import DatasetError

LOG = logging.getLogger(__name__)

POSE_FORMATS = ("kitti", "tum", "auto")


def numeric_rows(path: Path, width: int | None = None) -> np.ndarray:
    """Rows of numbers of a text file (blank lines and '#' comments skipped); DatasetError on bad rows."""
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read pose file {path}: {exc}") from exc
    rows: list[list[float]] = []
    for number, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip().replace(",", " ")
        if not line:
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as exc:
            raise DatasetError(f"{path}:{number}: not numbers: {line[:60]!r}") from exc
        if width is not None and len(values) != width:
            raise DatasetError(f"{path}:{number}: expected {width} numbers, got {len(values)}")
        if not all(np.isfinite(values)):
            raise DatasetError(f"{path}:{number}: non-finite value")
        rows.append(values)
    if not rows:
        raise DatasetError(f"pose file {path} holds no poses")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise DatasetError(f"pose file {path} mixes rows of {sorted(widths)} numbers")
    return np.array(rows, dtype=np.float64)


def detect_pose_format(path: Path) -> str:
    """ "kitti" (12 numbers a line) or "tum" (8 numbers a line)."""
    width = numeric_rows(path).shape[1]
    if width == 12:
        return "kitti"
    if width == 8:
        return "tum"
    raise DatasetError(f"pose file {path}: {width} numbers a line is neither KITTI (12) nor TUM (8)")


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI pose file -> (N, 4, 4) float64 (each line a row-major 3x4 matrix)."""
    rows = numeric_rows(path, 12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def read_tum_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM pose file -> (stamps (N,), poses (N, 4, 4)), sorted by stamp."""
    rows = numeric_rows(path, 8)
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    if np.any(np.diff(rows[:, 0]) <= 0):
        raise DatasetError(f"pose file {path}: repeated stamps")
    return rows[:, 0], poses_from_tq(rows[:, 1:4], rows[:, 4:8])


def poses_from_tq(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from translations (N, 3) and quaternions (N, 4) x, y, z, w."""
    norms = np.linalg.norm(q_xyzw, axis=1)
    if np.any(norms < 1e-9):
        raise DatasetError("zero quaternion in poses")
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(q_xyzw / norms[:, None]).as_matrix()
    poses[:, :3, 3] = t
    return poses


def trajectory_from_tq(stamps: Any, t: Any, q_xyzw: Any) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, (N, 4, 4) poses) sorted by stamp, repeated stamps dropped (the first kept), from t and q lists."""
    order = np.argsort(stamps, kind="stable")
    st = np.asarray(stamps)[order]
    keep = np.r_[True, np.diff(st) > 0]
    return st[keep], poses_from_tq(np.asarray(t)[order], np.asarray(q_xyzw)[order])[keep]


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray, tolerance: float = 0.05) -> np.ndarray:
    """Poses at `query` stamps: linear translation, slerp rotation; NaN poses where outside the coverage.

    Stamps up to `tolerance` seconds outside the first/last pose take that pose.
    """
    query = np.asarray(query, dtype=np.float64)
    out = np.full((len(query), 4, 4), np.nan)
    if len(stamps) == 1:
        ok = np.abs(query - stamps[0]) <= tolerance
        out[ok] = poses[0]
        return out
    inside = (query >= stamps[0] - tolerance) & (query <= stamps[-1] + tolerance)
    q = np.clip(query[inside], stamps[0], stamps[-1])
    slerp = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))
    res = np.tile(np.eye(4), (len(q), 1, 1))
    res[:, :3, :3] = slerp(q).as_matrix()
    for axis in range(3):
        res[:, axis, 3] = np.interp(q, stamps, poses[:, axis, 3])
    out[inside] = res
    return out


def pose_source(
    pose_file: Path, fmt: str, scan_stamps: np.ndarray | None, count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept indices, stamps, poses) of `count` scans from a pose file; TUM poses are interpolated by stamp."""
    pose_file = Path(pose_file)
    if fmt not in POSE_FORMATS:
        raise DatasetError(f"pose format must be one of {POSE_FORMATS}, got {fmt!r}")
    if fmt == "auto":
        fmt = detect_pose_format(pose_file)
    if fmt == "kitti":
        poses = read_kitti_poses(pose_file)
        if len(poses) != count:
            raise DatasetError(f"{pose_file} has {len(poses)} poses for {count} scans (KITTI format pairs by order)")
        stamps = scan_stamps if scan_stamps is not None else 0.1 * np.arange(count)
        return np.arange(count), stamps, poses
    tum_stamps, tum_poses = read_tum_poses(pose_file)
    if scan_stamps is None:
        if len(tum_stamps) != count:
            raise DatasetError(
                f"{pose_file} has {len(tum_poses)} poses for {count} scans whose names carry no stamps"
                " (TUM poses pair by order only when the counts agree)"
            )
        return np.arange(count), tum_stamps, tum_poses
    poses = interpolate_poses(tum_stamps, tum_poses, scan_stamps)
    kept = np.flatnonzero(np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1))
    if len(kept) < count:
        LOG.warning("%d of %d scans lie outside the poses of %s: skipped", count - len(kept), count, pose_file)
    if len(kept) == 0:
        raise DatasetError(f"no scan stamp lies within the poses of {pose_file}")
    return kept, scan_stamps[kept], poses[kept]
