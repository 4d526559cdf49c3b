"""Readers (and a writer) for scan files: KITTI `.bin` (float32 x, y, z, reflectance) and PCD via PyPI `pypcd4`."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from spherevlad_ros.errors import PointCloudError

KITTI_RECORD_BYTES = 16  # four float32


def read_kitti_bin(path: str | Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance from a KITTI velodyne `.bin` file."""
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise PointCloudError(f"{path}: KITTI scan is empty")
    if size % KITTI_RECORD_BYTES:
        raise PointCloudError(f"{path}: size {size} bytes is not a multiple of {KITTI_RECORD_BYTES} (4 float32)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def write_kitti_bin(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 4) x, y, z, reflectance (or (N, 3), reflectance 0) as a KITTI `.bin` file, atomically."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4) or points.shape[0] == 0:
        raise PointCloudError(f"KITTI points must be non-empty (N, 3) or (N, 4), got shape {points.shape}")
    out = np.zeros((points.shape[0], 4), dtype="<f4")
    out[:, : points.shape[1]] = points
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            out.tofile(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_pcd_structured(path: str | Path) -> np.ndarray:
    """Every field of a PCD file (ascii, binary or binary_compressed) as an (N,) structured array."""
    from pypcd4 import PointCloud

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(path)
    try:
        data = PointCloud.from_path(path).pc_data
    except Exception as exc:  # pypcd4 raises assorted types (ValueError, pydantic errors, struct errors)
        raise PointCloudError(f"{path}: not a readable PCD file ({type(exc).__name__}: {exc})") from exc
    data = np.asarray(data).reshape(-1)
    if data.dtype.names is None or data.size == 0:
        raise PointCloudError(f"{path}: PCD file has no points")
    return data


def read_pcd(path: str | Path) -> dict[str, np.ndarray]:
    """Fields of a PCD file by name, in file order."""
    data = read_pcd_structured(path)
    return {name: np.ascontiguousarray(data[name]) for name in data.dtype.names}


def _xyz_of(data: np.ndarray, path: str | Path) -> np.ndarray:
    missing = [a for a in ("x", "y", "z") if a not in data.dtype.names]
    if missing:
        raise PointCloudError(f"{path}: PCD file has no {'/'.join(missing)} field (fields: {data.dtype.names})")
    return np.stack([data[a] for a in ("x", "y", "z")], axis=1).astype(np.float32)


def read_pcd_xyz(path: str | Path, *, remove_nonfinite: bool = True) -> np.ndarray:
    """(N, 3) float32 x, y, z of a PCD file, without NaN/Inf points unless told otherwise."""
    xyz = _xyz_of(read_pcd_structured(path), path)
    if remove_nonfinite:
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        if xyz.shape[0] == 0:
            raise PointCloudError(f"{path}: PCD file has no finite point")
    return xyz


def read_scan(path: str | Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity from a `.bin` (KITTI) or `.pcd` file; intensity 0 where there is none."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_kitti_bin(path)
    if suffix != ".pcd":
        raise PointCloudError(f"{path}: unknown scan format '{suffix}' (expected .bin or .pcd)")
    data = read_pcd_structured(path)
    xyz = _xyz_of(data, path)
    out = np.zeros((xyz.shape[0], 4), dtype=np.float32)
    out[:, :3] = xyz
    name = next((n for n in ("intensity", "reflectance", "i") if n in data.dtype.names), None)
    if name is not None and data[name].ndim == 1:
        out[:, 3] = data[name]
    out = out[np.isfinite(xyz).all(axis=1)]
    if out.shape[0] == 0:
        raise PointCloudError(f"{path}: PCD file has no finite point")
    return out
