"""Sensor models: beam layouts, vertical field of view, range limits, per-point times, motion distortion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from spherevlad_ros.sim import SENSORS, generate_world, get_sensor, render_scan

SPEC = {  # beams, lowest and highest elevation (deg), max range (m)
    "vlp16": (16, -15.0, 15.0, 100.0),
    "hdl64": (64, -24.8, 2.0, 120.0),
    "os1_64": (64, -22.5, 22.5, 120.0),
    "os1_128": (128, -22.5, 22.5, 120.0),
}


@pytest.fixture(scope="module")
def world():
    return generate_world("urban", seed=11, size=300.0)


def _street_pose(world, sensor) -> np.ndarray:
    pl = world.roads.polylines[0]
    x, y = pl[len(pl) // 2]
    T = np.eye(4)
    T[:3, 3] = [x, y, float(world.height(x, y)) + sensor.mount_height]
    return T


def test_sensor_table_matches_datasheets():
    assert set(SENSORS) == set(SPEC)
    for name, (beams, lo, hi, max_range) in SPEC.items():
        s = get_sensor(name)
        assert s.beams == beams
        assert s.vertical_fov_deg == pytest.approx((lo, hi), abs=1e-9)
        assert s.max_range == max_range
        assert s.rate_hz == 10.0
    hdl = get_sensor("hdl64")
    upper = np.diff(hdl.elevations_deg[:32])
    lower = np.diff(hdl.elevations_deg[32:])
    assert np.allclose(upper, upper[0]) and abs(upper[0]) < abs(lower[0])  # finer upper block, as on the HDL-64E
    with pytest.raises(ValueError, match="unknown sensor"):
        get_sensor("hdl32")


@pytest.mark.parametrize("name", sorted(SPEC))
def test_scan_has_the_sensors_beams_fov_and_ranges(world, name):
    sensor = get_sensor(name)
    pts, times = render_scan(world, sensor, _street_pose(world, sensor), rng=1, return_times=True)
    assert pts.dtype == np.float32 and pts.shape[1] == 4 and times.dtype == np.float64
    assert 0.2 * sensor.beams * sensor.columns < len(pts) <= sensor.beams * sensor.columns
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.min() >= sensor.min_range and r.max() <= sensor.max_range
    elev = np.rad2deg(np.arcsin(pts[:, 2] / r))
    lo, hi = sensor.vertical_fov_deg
    assert elev.min() >= lo - 0.2 and elev.max() <= hi + 0.2
    # Every point lies on one of the beams; most beams see something in a street.
    table = np.asarray(sensor.elevations_deg)
    nearest = np.abs(elev[:, None] - table[None, :]).min(axis=1)
    assert np.quantile(nearest, 0.99) < 0.15
    rings = np.unique(np.abs(elev[:, None] - table[None, :]).argmin(axis=1))
    assert len(rings) >= 0.75 * sensor.beams
    assert times.min() >= 0.0 and times.max() < sensor.period
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))


def test_same_rng_same_scan_other_rng_other_noise(world):
    sensor = get_sensor("vlp16")
    T = _street_pose(world, sensor)
    a = render_scan(world, sensor, T, rng=5)
    assert np.array_equal(a, render_scan(world, sensor, T, rng=5))
    assert not np.array_equal(a, render_scan(world, sensor, T, rng=6))


def test_wet_patches_from_the_table_are_the_hashed_ones():
    from spherevlad_ros.sim.render import _wet_cells, _wet_patch

    xy = np.random.default_rng(0).uniform(-590.0, 590.0, (5000, 2))
    cell = np.floor(xy / 3.0).astype(np.int64)
    hashed = _wet_cells(5, cell[:, 0] * 1_000_003 + cell[:, 1])
    assert np.array_equal(_wet_patch(xy, 5), hashed)
    assert np.array_equal(_wet_patch(np.vstack([xy, [[900.0, 0.0]]]), 5)[:-1], hashed)  # outside the table
    assert 0.3 < hashed.mean() < 0.37


def test_bad_pose_is_rejected(world):
    with pytest.raises(ValueError, match="4x4"):
        render_scan(world, "vlp16", np.full((4, 4), np.nan))


def test_motion_distortion_is_undone_by_deskewing_with_the_true_motion(world):
    sensor = get_sensor("vlp16")
    T0 = _street_pose(world, sensor)
    speed = np.array([15.0, 0.0, 0.0])  # m/s along x, a fast car to make the effect plain

    def pose_at(t):
        T = np.repeat(T0[None], len(t), axis=0)
        T[:, :3, 3] += np.asarray(t)[:, None] * speed
        return T

    static = render_scan(world, sensor, T0, rng=2)
    moving, times = render_scan(world, sensor, T0, rng=2, pose_at=pose_at, return_times=True)
    deskewed = moving[:, :3] + times[:, None] * speed  # into the frame at the sweep start
    # Compare off-ground structure (a shifted ground plane still lies on the ground plane).
    tree = cKDTree(static[static[:, 2] > -1.0, :3])
    above = moving[:, 2] > -1.0
    raw_err = np.mean(tree.query(moving[above, :3])[0])
    fixed_err = np.mean(tree.query(deskewed[above])[0])
    assert raw_err > 0.15
    assert fixed_err < 0.5 * raw_err


def test_hdl64_near_returns_fade_like_kittis(world):
    from dataclasses import replace

    sensor = get_sensor("hdl64").without_ego()
    assert sensor.near_range > sensor.min_range
    T = _street_pose(world, sensor)
    T[2, 3] -= sensor.mount_height - 1.1  # mounted low: the lowest beams reach the road 2.6-2.9 m away
    ranges = {}
    for label, model in (("fading", sensor), ("sharp", replace(sensor, near_range=0.0))):
        pts = render_scan(world, model, T, rng=3)
        ranges[label] = np.linalg.norm(pts[:, :3], axis=1)
    near = {k: int(np.sum(r < sensor.near_range + 0.2)) for k, r in ranges.items()}
    far = {k: int(np.sum(r > 10.0)) for k, r in ranges.items()}
    assert near["fading"] < 0.65 * near["sharp"] and near["sharp"] > 1000, near
    assert far["fading"] == pytest.approx(far["sharp"], rel=0.02)  # only near returns fade
