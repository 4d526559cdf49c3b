"""KITTI .bin and PCD readers: real files, every PCD encoding, bad files."""

from __future__ import annotations

import numpy as np
import pytest
from pypcd4 import Encoding, PointCloud

from spherevlad_ros.errors import PointCloudError
from spherevlad_ros.io.scan_io import (
    read_kitti_bin,
    read_pcd,
    read_pcd_structured,
    read_pcd_xyz,
    read_scan,
    write_kitti_bin,
)

RNG = np.random.default_rng(3)


def test_kitti_round_trip(tmp_path) -> None:
    points = RNG.normal(0, 20, (1000, 4)).astype(np.float32)
    write_kitti_bin(tmp_path / "000000.bin", points)
    np.testing.assert_array_equal(read_kitti_bin(tmp_path / "000000.bin"), points)
    np.testing.assert_array_equal(read_scan(tmp_path / "000000.bin"), points)
    write_kitti_bin(tmp_path / "xyz.bin", points[:, :3])
    back = read_kitti_bin(tmp_path / "xyz.bin")
    np.testing.assert_array_equal(back[:, :3], points[:, :3])
    assert (back[:, 3] == 0).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000.bin", "xyz.bin"]  # no temporary files left


def test_bad_kitti_files(tmp_path) -> None:
    (tmp_path / "empty.bin").write_bytes(b"")
    (tmp_path / "odd.bin").write_bytes(bytes(20))
    with pytest.raises(PointCloudError, match="empty"):
        read_kitti_bin(tmp_path / "empty.bin")
    with pytest.raises(PointCloudError, match="not a multiple of 16"):
        read_kitti_bin(tmp_path / "odd.bin")
    with pytest.raises(FileNotFoundError):
        read_kitti_bin(tmp_path / "missing.bin")
    with pytest.raises(PointCloudError, match="shape"):
        write_kitti_bin(tmp_path / "bad.bin", np.zeros((5, 2)))
    with pytest.raises(PointCloudError, match="shape"):
        write_kitti_bin(tmp_path / "bad.bin", np.zeros((0, 4)))


@pytest.mark.parametrize("encoding", [Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED])
def test_pcd_encodings(tmp_path, encoding) -> None:
    xyzi = RNG.normal(0, 10, (200, 4)).astype(np.float32)
    xyzi[3, 1] = np.nan
    path = tmp_path / "cloud.pcd"
    PointCloud.from_xyzi_points(xyzi).save(path, encoding=encoding)
    fields = read_pcd(path)
    assert list(fields) == ["x", "y", "z", "intensity"]
    got = np.stack(list(fields.values()), 1)
    if encoding == Encoding.ASCII:  # text keeps ~8 significant digits
        np.testing.assert_allclose(got, xyzi, rtol=1e-6, equal_nan=True)
    else:
        np.testing.assert_array_equal(got, xyzi)
    assert read_pcd_structured(path).shape == (200,)
    xyz = read_pcd_xyz(path)
    assert xyz.shape == (199, 3) and xyz.dtype == np.float32 and np.isfinite(xyz).all()
    assert read_pcd_xyz(path, remove_nonfinite=False).shape == (200, 3)
    scan = read_scan(path)
    assert scan.shape == (199, 4)
    np.testing.assert_allclose(scan, np.delete(xyzi, 3, axis=0), rtol=1e-6)


def test_bad_pcd_files(tmp_path) -> None:
    (tmp_path / "junk.pcd").write_bytes(b"not a pcd\n\x00\x01")
    with pytest.raises(PointCloudError, match="not a readable PCD"):
        read_pcd(tmp_path / "junk.pcd")
    truncated = tmp_path / "truncated.pcd"
    PointCloud.from_xyz_points(np.ones((100, 3), np.float32)).save(truncated)
    truncated.write_bytes(truncated.read_bytes()[:-100])
    with pytest.raises(PointCloudError, match=str(truncated.name)):
        read_pcd(truncated)
    no_z = tmp_path / "no_z.pcd"
    PointCloud.from_points(np.ones((10, 2), np.float32), ("x", "y"), (np.float32, np.float32)).save(no_z)
    with pytest.raises(PointCloudError, match="no z field"):
        read_pcd_xyz(no_z)
    nan = tmp_path / "nan.pcd"
    PointCloud.from_xyz_points(np.full((4, 3), np.nan, np.float32)).save(nan)
    with pytest.raises(PointCloudError, match="no finite point"):
        read_pcd_xyz(nan)
    with pytest.raises(FileNotFoundError):
        read_pcd(tmp_path / "missing.pcd")
    with pytest.raises(PointCloudError, match="unknown scan format"):
        read_scan(tmp_path / "cloud.ply")


@pytest.mark.shared
def test_real_sensor_pcds(sensors_dir) -> None:
    files = sorted(sensors_dir.glob("*.pcd"))
    assert len(files) == 12
    for path in files:
        fields = read_pcd(path)
        xyz = read_pcd_xyz(path)
        assert list(fields)[:3] == ["x", "y", "z"], path.name
        assert xyz.shape[0] > 5000 and np.isfinite(xyz).all(), path.name
        # Real sensor returns lie within a few hundred metres, not garbage from a misread layout.
        assert np.abs(xyz).max() < 500.0 and np.linalg.norm(xyz, axis=1).mean() > 1.0, path.name
    vlp16 = read_pcd(sensors_dir / "velodyne_vlp16.pcd")
    assert set(vlp16) >= {"intensity", "channel", "time_stamp"} and vlp16["channel"].max() == 15


@pytest.mark.shared
def test_real_kitti_scans(kitti_root) -> None:
    for sequence in sorted(p for p in kitti_root.iterdir() if p.is_dir()):
        scans = sorted((sequence / "velodyne").glob("*.bin"))
        assert len(scans) == 10, sequence.name
        points = read_kitti_bin(scans[0])
        assert points.shape[1] == 4 and 100_000 < points.shape[0] < 140_000
        assert np.isfinite(points).all() and np.abs(points[:, :3]).max() < 200.0
        assert 0.0 <= points[:, 3].min() and points[:, 3].max() <= 1.0  # KITTI reflectance
