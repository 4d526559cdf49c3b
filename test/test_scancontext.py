"""Scan Context: grid contents, rotation by sector multiples, yaw estimate, ring-key search."""

from __future__ import annotations

import numpy as np
import pytest

from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.errors import PointCloudError


def rotz(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (points @ R.T).astype(np.float32)


def scene(seed: int, n: int = 3000) -> np.ndarray:
    """A cloud whose points sit away from sector boundaries (so exact sector rotations stay exact)."""
    rng = np.random.default_rng(seed)
    sector = rng.integers(0, 60, n)
    theta = (sector + rng.uniform(0.1, 0.9, n)) * np.deg2rad(6.0)
    r = rng.uniform(1.0, 79.0, n) ** rng.uniform(0.8, 1.0, n)
    z = rng.uniform(-2.0, 6.0, n) * (1 + np.sin(sector / 5.0))
    return np.c_[r * np.cos(theta), r * np.sin(theta), z].astype(np.float32)


def test_is_a_descriptor_with_paper_shape():
    sc = ScanContextDescriptor()
    assert isinstance(sc, Descriptor)
    assert sc.dim == 1200 and sc.name == "scancontext"
    assert "r20" in sc.identity and "s60" in sc.identity


def test_grid_holds_max_height_above_reference():
    sc = ScanContextDescriptor(rings=2, sectors=4, max_range=10.0, height_offset=2.0)
    pts = np.array([[1.0, 0.1, 0.5], [2.0, 0.2, 1.5], [0.1, 1.0, -3.0], [7.0, -0.5, 0.0], [20.0, 0.0, 5.0]])
    grid = sc.compute(pts).reshape(2, 4)
    expected = np.zeros((2, 4), np.float32)
    expected[0, 0] = 3.5  # max of 2.5, 3.5
    expected[1, 3] = 2.0  # ring 1, sector 3 (theta just below 2 pi)
    # The point 3 m below the sensor clips to 0 (empty), the one beyond max_range is dropped.
    np.testing.assert_allclose(grid, expected)
    assert sc.compute(np.zeros((0, 3))).shape == (8,)
    with pytest.raises(PointCloudError):
        sc.compute(np.zeros((4, 2)))


def test_rotation_by_any_sector_multiple_same_distance_and_right_yaw():
    sc = ScanContextDescriptor()
    cloud, other = scene(0), scene(1)
    base, other_desc = sc.compute(cloud), sc.compute(other)
    to_other = sc.distance(base, other_desc[None])[0]
    for k in range(60):
        angle = np.deg2rad(6.0 * k)
        rotated = sc.compute(rotz(cloud, angle))
        dist, yaw = sc.distance_and_yaw(rotated, np.stack([base, other_desc]))
        assert dist[0] == pytest.approx(0.0, abs=1e-9), k
        # The yaw maps the query (rotated) frame back into the database frame.
        assert np.cos(yaw[0] + angle) == pytest.approx(1.0, abs=1e-9), k
        assert -np.pi < yaw[0] <= np.pi
        # Distance to any other entry is unchanged by rotating the query.
        assert dist[1] == pytest.approx(to_other, abs=1e-9), k
        np.testing.assert_allclose(sc.ring_key(rotated), sc.ring_key(base))


def test_yaw_aligns_points():
    sc = ScanContextDescriptor()
    cloud = scene(2)
    query = rotz(cloud, np.deg2rad(42.0))  # seven sectors
    _, yaw = sc.distance_and_yaw(sc.compute(query), sc.compute(cloud)[None])
    back = rotz(query, yaw[0])
    np.testing.assert_allclose(back, cloud, atol=1e-3)


def test_distance_properties():
    sc = ScanContextDescriptor()
    a, b = sc.compute(scene(3)), sc.compute(scene(4))
    d = sc.distance(a, np.stack([a, b, np.zeros_like(a)]))
    assert d[0] == pytest.approx(0.0, abs=1e-9)
    assert 0.0 < d[1] <= 1.0
    assert d[2] == 1.0  # nothing to compare with an empty grid
    assert sc.distance(a, np.zeros((0, sc.dim))).shape == (0,)
    with pytest.raises(ValueError):
        sc.distance(a, np.zeros((2, 10)))


def test_ring_key_search_finds_rotated_place():
    sc = ScanContextDescriptor(candidates=10)
    db = sc.compute_batch([scene(s) for s in range(30)])
    query = sc.compute(rotz(scene(17), np.deg2rad(-90.0)))
    tree = sc.build_tree(db)
    idx, dist, yaw = sc.search(query, db, k=3, tree=tree)
    assert idx[0] == 17 and dist[0] == pytest.approx(0.0, abs=1e-9)
    assert np.cos(yaw[0] - np.pi / 2) == pytest.approx(1.0)
    assert len(idx) == 3 and np.all(np.diff(dist) >= 0)
    mean_key = ScanContextDescriptor(ring_key="mean")
    assert mean_key.ring_key(db).shape == (30, 20)
