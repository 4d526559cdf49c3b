"""Submaps: gravity alignment, voxel downsampling, key-pose spacing, accumulation, bounded memory, cache."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spherevlad_ros.core.geometry import gravity_aligned
from spherevlad_ros.core.submaps import (
    Submap,
    SubmapBuilder,
    SubmapCache,
    SubmapConfig,
    build_submaps,
    voxel_downsample,
)
from spherevlad_ros.errors import PointCloudError


def pose(x: float, y: float = 0.0, z: float = 0.0, yaw: float = 0.0, roll: float = 0.0, pitch: float = 0.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def world_points(seed: int = 0, n: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-20, 120, n), rng.uniform(-30, 30, n), np.zeros(n)]
    poles = np.c_[np.repeat(np.arange(0, 100, 10.0), 20), np.full(200, 8.0), np.tile(np.linspace(0, 5, 20), 10)]
    return np.vstack([ground, poles])


def observe(points_world: np.ndarray, T_world_sensor: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(T_world_sensor)
    return (points_world @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def straight_drive(n: int = 60, step: float = 1.0, **kw):
    world = world_points()
    frames = []
    for i in range(n):
        T = pose(i * step, 0.0, 1.7, **kw)
        frames.append((0.1 * i, observe(world, T), T))
    return world, frames


def test_gravity_aligned_keeps_position_and_yaw_only():
    T = pose(3.0, -2.0, 1.5, yaw=0.7, roll=0.1, pitch=-0.2)
    G = gravity_aligned(T)
    np.testing.assert_allclose(G[:3, 3], T[:3, 3])
    np.testing.assert_allclose(G[:3, 2], [0, 0, 1], atol=1e-12)
    x_dir = T[:2, 0] / np.linalg.norm(T[:2, 0])
    np.testing.assert_allclose(G[:2, 0], x_dir, atol=1e-12)
    np.testing.assert_allclose(G[:3, :3] @ G[:3, :3].T, np.eye(3), atol=1e-12)


def test_voxel_downsample_centroids_and_extra_columns():
    pts = np.array([[0.1, 0.1, 0.1, 1.0], [0.3, 0.3, 0.3, 3.0], [1.5, 0.2, 0.2, 5.0]], dtype=np.float32)
    out = voxel_downsample(pts, 1.0)
    assert out.shape == (2, 4) and out.dtype == np.float32
    out = out[np.argsort(out[:, 0])]
    np.testing.assert_allclose(out[0], [0.2, 0.2, 0.2, 2.0], atol=1e-6)
    np.testing.assert_allclose(out[1], pts[2], atol=1e-6)
    assert voxel_downsample(np.zeros((0, 3), np.float32), 0.5).shape == (0, 3)
    rng = np.random.default_rng(1)
    cloud = rng.uniform(-10, 10, (5000, 3)).astype(np.float32)
    down = voxel_downsample(cloud, 2.0)
    assert len(down) == len(np.unique(np.floor(cloud / 2.0), axis=0))


def test_voxel_downsample_is_the_float64_mean_per_voxel_in_key_order():
    # the submaps, and so the replay's closures, depend on these exact bytes: the mean of each voxel's points
    # summed in float64 in input order, voxels in ascending (x, y, z) key order
    rng = np.random.default_rng(4)
    cloud = np.concatenate([rng.normal(0, 20, (3000, 4)), np.round(rng.uniform(-3, 3, (2000, 4)), 1)])
    cloud = cloud.astype(np.float32)
    # 0.4 m: keys and positions packed into one sorted int64; 1e-4 m over a 1e6 m spread: too many keys for that
    for scale, voxel in [(1.0, 0.4), (1e5, 1e-4)]:
        scaled = cloud * np.float32(scale)
        cell = np.floor(scaled[:, :3].astype(np.float64) / voxel).astype(np.int64)
        _, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
        expected = np.stack(
            [np.bincount(inverse.ravel(), weights=scaled[:, c].astype(np.float64)) / counts for c in range(4)], 1
        ).astype(np.float32)
        np.testing.assert_array_equal(voxel_downsample(scaled, voxel), expected)


def test_voxel_downsample_rejects_bad_shape():
    with pytest.raises(PointCloudError):
        voxel_downsample(np.zeros((5, 2)), 0.5)


def test_key_poses_every_spacing_and_submap_frame():
    world, frames = straight_drive(n=60, step=1.0)
    config = SubmapConfig(spacing=5.0, window=10.0, radius=30.0, voxel_size=0.0, max_scans=40)
    submaps = build_submaps(frames, config)
    assert [s.id for s in submaps] == list(range(len(submaps)))
    np.testing.assert_allclose([s.distance for s in submaps], np.arange(0, 60, 5.0))
    s = submaps[4]  # key at x = 20
    np.testing.assert_allclose(s.pose[:3, 3], [20.0, 0.0, 1.7])
    np.testing.assert_allclose(s.scan_stamps, 0.1 * np.arange(15, 26), atol=1e-9)
    assert np.all(np.linalg.norm(s.points, axis=1) <= 30.0 + 1e-4)
    # Every submap point is a world point seen from the key pose.
    back = s.points.astype(np.float64) + s.pose[:3, 3]
    tree_d = np.min(np.linalg.norm(back[:200, None, :] - world[None, :, :], axis=2), axis=1)
    assert tree_d.max() < 1e-3


def test_gravity_aligned_submap_of_tilted_sensor_has_flat_ground():
    _, frames = straight_drive(n=30, step=1.0, roll=0.15, pitch=-0.1, yaw=0.0)
    submaps = build_submaps(frames, SubmapConfig(spacing=5.0, window=10.0, radius=25.0, voxel_size=0.0))
    ground = submaps[2].points[np.abs(submaps[2].points[:, 2] + 1.7) < 0.2]
    assert len(ground) > 100
    assert np.ptp(ground[:, 2]) < 1e-3  # flat plane z = -1.7 in the submap frame


def test_incremental_equals_offline_and_flush_completes_pending():
    _, frames = straight_drive(n=40, step=0.7)
    config = SubmapConfig(spacing=3.0, window=8.0, radius=20.0, voxel_size=0.5)
    builder = SubmapBuilder(config)
    online: list[Submap] = []
    for stamp, points, T in frames:
        online.extend(builder.add(points, T, stamp))
    completed_before_flush = len(online)
    online.extend(builder.flush())
    assert len(online) > completed_before_flush
    offline = build_submaps(frames, config)
    assert len(online) == len(offline)
    for a, b in zip(online, offline, strict=True):
        assert a.id == b.id and a.stamp == b.stamp
        np.testing.assert_array_equal(a.points, b.points)
    assert builder.flush() == []


def test_deferred_builder_gives_the_same_submaps_when_built():
    """The pipeline defers merging to its worker thread; what it builds there is what the builder would return."""
    _, frames = straight_drive(n=30, step=0.7)
    config = SubmapConfig(spacing=3.0, window=8.0, radius=20.0, voxel_size=0.5)
    eager, deferred = SubmapBuilder(config), SubmapBuilder(config, deferred=True)
    a: list[Submap] = []
    b: list = []
    for stamp, points, T in frames:
        a.extend(eager.add(points, T, stamp))
        b.extend(deferred.add(points, T, stamp))
    a.extend(eager.flush())
    b.extend(deferred.flush())
    assert len(a) == len(b) > 3
    for x, pending in zip(a, b, strict=True):
        y = pending.build()
        assert (x.id, x.stamp, x.distance) == (y.id, y.stamp, y.distance)
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.scan_stamps, y.scan_stamps)


def test_submap_completes_half_window_after_key():
    _, frames = straight_drive(n=30, step=1.0)
    builder = SubmapBuilder(SubmapConfig(spacing=5.0, window=10.0, radius=20.0))
    completed_at = {}
    for i, (stamp, points, T) in enumerate(frames):
        for s in builder.add(points, T, stamp):
            completed_at[s.id] = i
    assert completed_at[0] == 5 and completed_at[1] == 10 and completed_at[2] == 15


def test_memory_bounded_long_and_parked_drive():
    rng = np.random.default_rng(0)
    config = SubmapConfig(spacing=3.0, window=20.0, radius=30.0, voxel_size=1.0, max_scans=20)
    builder = SubmapBuilder(config)
    scan = rng.uniform(-40, 40, (3000, 3)).astype(np.float32)
    peak = 0
    for i in range(600):
        builder.add(scan, pose(0.5 * i), 0.1 * i)
        peak = max(peak, builder.buffered_scans)
    assert peak <= (config.window + config.spacing) / config.min_step + 2
    builder.reset()
    for i in range(300):  # parked: one scan kept, one submap
        out = builder.add(scan, pose(0.0), 0.1 * i)
        assert out == []
        assert builder.buffered_scans == 1
    flushed = builder.flush()
    assert len(flushed) == 1 and len(flushed[0].scan_stamps) == 1


def test_max_scans_limits_accumulation():
    _, frames = straight_drive(n=50, step=0.2)
    submaps = build_submaps(frames, SubmapConfig(spacing=2.0, window=10.0, radius=20.0, voxel_size=0.5, max_scans=5))
    assert max(len(s.scan_stamps) for s in submaps) <= 6


def test_bad_input_is_rejected_or_cleaned():
    builder = SubmapBuilder(SubmapConfig(spacing=1.0, window=0.0))
    with pytest.raises(PointCloudError):
        builder.add(np.zeros((10, 2)), np.eye(4), 0.0)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        builder.add(np.zeros((10, 3)), bad, 0.0)
    with pytest.raises(ValueError):
        builder.add(np.zeros((10, 3)), np.eye(4), float("nan"))
    pts = np.array([[1, 2, 3], [np.nan, 0, 0], [np.inf, 1, 1]], dtype=np.float32)
    (submap,) = builder.add(pts, np.eye(4), 0.0)
    assert np.all(np.isfinite(submap.points)) and len(submap.points) == 1
    with pytest.raises(ValueError):
        SubmapConfig(spacing=0.0)


def test_cache_second_run_reads_no_frames(tmp_path):
    _, frames = straight_drive(n=25, step=1.0)
    config = SubmapConfig(spacing=4.0, window=8.0, radius=20.0, voxel_size=0.5)
    calls = []

    def source():
        calls.append(1)
        return frames

    cache = SubmapCache(tmp_path)
    first = cache.get_or_build(source, config, fingerprint="drive-a", progress=False)
    second = cache.get_or_build(source, config, fingerprint="drive-a", progress=False)
    assert len(calls) == 1
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.scan_stamps, b.scan_stamps)
    other = SubmapConfig(spacing=6.0, window=8.0, radius=20.0, voxel_size=0.5)
    cache.get_or_build(source, other, fingerprint="drive-a", progress=False)
    cache.get_or_build(source, config, fingerprint="drive-b", progress=False)
    assert len(calls) == 3
    # A corrupted cache is rebuilt, never trusted.
    directory = tmp_path / cache.key("drive-a", config)
    (directory / "submaps.npz").write_bytes(b"garbage")
    again = cache.get_or_build(source, config, fingerprint="drive-a", progress=False)
    assert len(calls) == 4 and len(again) == len(first)


def test_cache_content_fingerprint_without_dataset_identity(tmp_path):
    _, frames = straight_drive(n=12, step=1.0)
    config = SubmapConfig(spacing=4.0, window=4.0, radius=20.0)
    cache = SubmapCache(tmp_path)
    a = cache.get_or_build(frames, config, progress=False)
    moved = [(s, p + np.float32(0.5), T) for s, p, T in frames]
    b = cache.get_or_build(moved, config, progress=False)
    assert len(list(tmp_path.iterdir())) == 2
    assert not np.array_equal(a[0].points, b[0].points)


def test_thin_scan_keeps_one_original_point_per_voxel():
    from spherevlad_ros.core.submaps import thin_scan

    rng = np.random.default_rng(3)
    cloud = rng.uniform(-10, 10, (4000, 3)).astype(np.float32)
    thin = thin_scan(cloud, 2.0)
    assert thin.dtype == np.float32 and thin.shape[1] == 3
    assert len(thin) == len(np.unique(np.floor(cloud / 2.0), axis=0))
    assert len(np.unique(np.floor(thin / 2.0), axis=0)) == len(thin)
    originals = {tuple(p) for p in cloud.round(4)}
    assert all(tuple(p) in originals for p in thin.round(4))
    assert thin_scan(np.zeros((0, 3), np.float32), 1.0).shape == (0, 3)


def test_pending_submap_sides_hold_the_scans_of_one_side_of_the_key_pose():
    builder = SubmapBuilder(SubmapConfig(spacing=4.0, window=8.0, voxel_size=0.0), deferred=True)
    done = []
    for k in range(12):
        pose = np.eye(4)
        pose[0, 3] = float(k)
        done += builder.add(np.full((5, 3), float(k)), pose, float(k))
    first, second = done[0], done[1]  # key poses at 0 m and 4 m
    assert first.side("ahead") is None  # the drive's first submap is one-sided already: every scan is ahead
    assert list(first.side("behind").scan_stamps) == [0.0]  # only the key scan
    assert list(second.scan_stamps) == [0, 1, 2, 3, 4, 5, 6, 7, 8]
    ahead, behind = second.side("ahead"), second.side("behind")
    assert list(ahead.scan_stamps) == [4, 5, 6, 7, 8] and list(behind.scan_stamps) == [0, 1, 2, 3, 4]
    assert np.array_equal(np.unique(ahead.build().points[:, 0]), [4, 6, 8, 10, 12])  # scan k at x = 2k - 4 m
    assert (ahead.id, ahead.stamp, ahead.distance) == (second.id, second.stamp, second.distance)
    with pytest.raises(ValueError, match="side"):
        second.side("left")
