"""Spherical projection: pixel placement, nearest point wins, radius cut, degenerate clouds, official match."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spherevlad_ros.errors import PointCloudError
from spherevlad_ros.model.projection import ProjectionConfig, _columns, project_numpy, project_points, project_tensor

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
RAW = ProjectionConfig(normalisation="none")


def direction(colatitude: float, azimuth_yaw: float, r: float = 10.0) -> np.ndarray:
    """Point at range r, colatitude from the zenith, yaw = -atan2(y, x) (the official azimuth angle)."""
    phi = -azimuth_yaw
    return np.array(
        [r * math.sin(colatitude) * math.cos(phi), r * math.sin(colatitude) * math.sin(phi), r * math.cos(colatitude)]
    )


def nonzero_pixels(image: np.ndarray) -> list[tuple[int, int]]:
    return [tuple(int(v) for v in idx) for idx in np.argwhere(image != 0)]


def test_axis_points_land_in_expected_pixels():
    cases = {
        (10.0, 0.0, 0.0): (32, 32),  # yaw 0: middle column, horizon row
        (0.0, 10.0, 0.0): (32, 16),  # +y: yaw -pi/2
        (0.0, -10.0, 0.0): (32, 48),  # -y: yaw +pi/2
        (-10.0, 0.0, 0.0): (32, 0),  # -x: yaw -pi, first column
        (0.01, 0.0, 10.0): (0, 32),  # zenith: row 0
        (0.01, 0.0, -10.0): (63, 32),  # nadir: last row
    }
    for point, pixel in cases.items():
        image = project_numpy(np.array([point], dtype=np.float32), RAW)
        assert nonzero_pixels(image) == [pixel], point


def test_grid_samples_land_in_their_own_pixel():
    b = 8
    config = ProjectionConfig(bandwidth=b, normalisation="none")
    for j in range(2 * b):
        beta = math.pi * (2 * j + 1) / (4 * b)  # the S2 grid's beta samples: row j
        for k in range(2 * b):
            yaw = -math.pi + (k + 0.5) * 2 * math.pi / (2 * b)
            image = project_numpy(direction(beta, yaw)[None].astype(np.float32), config)
            assert nonzero_pixels(image) == [(j, k)]


@pytest.mark.parametrize("order", [(0, 1, 2), (2, 1, 0), (1, 2, 0)])
def test_nearest_point_wins_regardless_of_order(order):
    points = np.stack([direction(1.0, 0.3, r) for r in (20.0, 5.0, 12.0)]).astype(np.float32)[list(order)]
    image = project_numpy(points, RAW)
    assert len(nonzero_pixels(image)) == 1
    assert image.max() == pytest.approx(5.0, rel=1e-6)


def test_permutation_invariant_on_real_sized_cloud():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=15.0, size=(5000, 3)).astype(np.float32)
    reference = project_numpy(points)
    np.testing.assert_array_equal(project_numpy(points[rng.permutation(len(points))]), reference)


def test_radius_cut():
    points = np.array([[49.0, 0.0, 0.0], [0.0, 60.0, 0.0]], dtype=np.float32)
    image = project_numpy(points, RAW)
    assert nonzero_pixels(image) == [(32, 32)]
    wide = project_numpy(points, ProjectionConfig(radius=70.0, normalisation="none"))
    assert len(nonzero_pixels(wide)) == 2


def test_official_normalisation():
    points = np.array([[10.0, 0.0, 0.0], [0.0, 40.0, 0.0]], dtype=np.float32)
    image = project_numpy(points)
    assert image.dtype == np.float32 and image.shape == (64, 64)
    assert image[32, 16] == pytest.approx(1.0)  # farthest pixel
    assert image[32, 32] == pytest.approx(2 * 10.0 / 40.0 - 1.0)  # range / max range, then (x - 0.5) / 0.5
    assert np.count_nonzero(image == -1.0) == 64 * 64 - 2  # empty pixels


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((0, 3), np.float32),
        np.array([[80.0, 0.0, 0.0], [0.0, 0.0, -51.0]], np.float32),
        np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 1.0], [np.inf, 0.0, 0.0]], np.float32),
    ],
    ids=["empty", "all-beyond-radius", "origin-and-nonfinite"],
)
def test_degenerate_clouds_give_defined_images(points):
    np.testing.assert_array_equal(project_numpy(points), -np.ones((64, 64), np.float32))
    np.testing.assert_array_equal(project_numpy(points, RAW), np.zeros((64, 64), np.float32))


def test_nonfinite_points_are_dropped_not_propagated():
    points = np.array([[10.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, np.inf, 1.0]], np.float32)
    image = project_numpy(points)
    assert np.isfinite(image).all()
    assert nonzero_pixels(image + 1.0) == [(32, 32)]


@pytest.mark.parametrize("signal", ["range", "height"])
@pytest.mark.parametrize("subcolumns", [1, 4])
def test_a_point_with_one_infinite_coordinate_is_dropped(signal, subcolumns):
    rng = np.random.default_rng(2)
    cloud = rng.normal(0, 25, (3000, 4)).astype(np.float32)  # x, y, z, intensity
    bad = np.array([[49.9, -np.inf, -28.1, 29.3], [0.6, -14.4, np.inf, 26.7], [np.inf, 3.0, 1.0, 0.0]])
    config = ProjectionConfig(32, 50.0, subcolumns=subcolumns, signal=signal)
    mixed = np.concatenate([cloud[:1500], bad, cloud[1500:]]).astype(np.float32)
    np.testing.assert_array_equal(project_numpy(mixed, config), project_numpy(cloud, config))
    # the projection's x, y, z rows are the exact coordinates: an infinity spreads to no other coordinate
    rows = _columns(torch.from_numpy(mixed))
    np.testing.assert_array_equal(rows.numpy(), mixed[:, :3].T)


def test_extra_columns_ignored_and_dtypes_accepted():
    rng = np.random.default_rng(1)
    points = rng.uniform(-30, 30, size=(1000, 4))
    reference = project_numpy(points[:, :3].astype(np.float32))
    np.testing.assert_array_equal(project_numpy(points), reference)
    np.testing.assert_array_equal(project_numpy(points.astype(np.float32)), reference)


def test_torch_numpy_and_torchscript_paths_agree():
    rng = np.random.default_rng(2)
    points = rng.uniform(-40, 40, size=(3000, 3)).astype(np.float32)
    tensor = torch.from_numpy(points)
    reference = project_numpy(points)
    np.testing.assert_array_equal(project_points(tensor).numpy(), reference)
    scripted = torch.jit.script(project_tensor)
    np.testing.assert_array_equal(scripted(tensor, 32, 50.0, "official").numpy(), reference)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(3)
    points = torch.from_numpy(rng.uniform(-40, 40, size=(20000, 3)).astype(np.float32))
    gpu = project_points(points.cuda())
    assert gpu.device.type == "cuda"
    cpu = project_points(points)
    assert (gpu.cpu() != cpu).float().mean() < 1e-3  # atan2/asin may differ in the last ulp at pixel borders


@pytest.mark.parametrize(
    "bad", [np.zeros((5,), np.float32), np.zeros((5, 2), np.float32), "points", np.zeros((2, 3), complex)]
)
def test_bad_input_raises_pointcloud_error(bad):
    with pytest.raises(PointCloudError):
        project_numpy(bad)


def test_bad_config_rejected():
    for kwargs in ({"bandwidth": 0}, {"radius": -1.0}, {"radius": float("nan")}, {"normalisation": "minmax"}):
        with pytest.raises(ValueError):
            ProjectionConfig(**kwargs)


def test_official_projection_of_kitti_scan_matches_golden_input(golden_path, kitti_root):
    # The reference file's input[3] is KITTI 00/000000 projected by the official code (range, 50 m, min-max, +-1).
    golden = torch.load(golden_path, weights_only=True)["input"][3, 0].numpy()
    scan = np.fromfile(kitti_root / "00" / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    image = project_numpy(scan)
    assert np.abs(image - golden).max() < 1e-6


def official_numpy_projection(points: np.ndarray, size: int = 64, radius: float = 50.0) -> np.ndarray:
    """The official LaserProjection.do_sph_projection (FOV [-90, 90]) after the radius cut, plus (x - 0.5) / 0.5."""
    depth = np.linalg.norm(points, 2, axis=1)
    points, depth = points[(depth > 0) & (depth <= radius)], depth[(depth > 0) & (depth <= radius)]
    yaw = -np.arctan2(points[:, 1], points[:, 0])
    pitch = np.arcsin(points[:, 2] / depth)
    proj_x = np.clip(np.floor(0.5 * (yaw / np.pi + 1.0) * size), 0, size - 1).astype(np.int32)
    proj_y = np.clip(np.floor((1.0 - (pitch + np.pi / 2) / np.pi) * size), 0, size - 1).astype(np.int32)
    grid = np.zeros((size, size), dtype=np.float32)
    order = np.argsort(depth)[::-1]
    grid[proj_y[order], proj_x[order]] = depth[order]
    grid = (grid - grid.min()) / (grid.max() - grid.min())
    return (grid - 0.5) / 0.5


def test_matches_official_numpy_formula_on_random_clouds():
    rng = np.random.default_rng(4)
    differing = 0
    for _ in range(5):
        points = (rng.normal(size=(20000, 3)) * [20.0, 20.0, 5.0]).astype(np.float32)
        ours = project_numpy(points)
        differing += int(np.count_nonzero(np.abs(ours - official_numpy_projection(points)) > 1e-6))
    assert differing <= 5  # float rounding at pixel borders only


def test_voxel_snaps_points_to_voxel_centres():
    rng = np.random.default_rng(3)
    centres = (np.floor(rng.uniform(-30, 30, (2000, 3)) / 0.4) + 0.5) * 0.4
    jitter = rng.uniform(-0.19, 0.19, (2000, 3))
    cfg = ProjectionConfig(voxel=0.4)
    snapped = project_numpy((centres + jitter).astype(np.float32), cfg)
    np.testing.assert_allclose(snapped, project_numpy(centres.astype(np.float32), cfg), atol=1e-6)
    # a denser copy of the same surfaces (several points per voxel) projects to the same panorama
    dense = np.concatenate([centres + rng.uniform(-0.19, 0.19, (2000, 3)) for _ in range(4)]).astype(np.float32)
    np.testing.assert_allclose(project_numpy(dense, cfg), snapped, atol=1e-6)
    assert not np.allclose(project_numpy((centres + jitter).astype(np.float32)), snapped)
    with pytest.raises(ValueError, match="voxel"):
        ProjectionConfig(voxel=-1.0)


def test_subcolumns_average_the_nearest_range_of_azimuth_slices():
    cfg = ProjectionConfig(normalisation="none", subcolumns=4)
    # two points in one pixel, in different slices: the pixel holds their mean; one slice: their minimum
    col_width = 2 * np.pi / 64
    az = np.array([0.3 * col_width, 0.8 * col_width]) - np.pi + 1e-6  # column 63's first and last slice
    pts = np.stack([np.cos(-az) * [5.0, 9.0], np.sin(-az) * [5.0, 9.0], [0.0, 0.0]], 1).astype(np.float32)
    image = project_numpy(pts, cfg)
    assert image.max() == pytest.approx(7.0, abs=1e-4)
    same_slice = np.stack([np.cos(-az[:1]) * [5.0, 9.0], np.sin(-az[:1]) * [5.0, 9.0], [0.0, 0.0]], 1)
    assert project_numpy(same_slice.astype(np.float32), cfg).max() == pytest.approx(5.0, abs=1e-4)
    np.testing.assert_array_equal(project_numpy(pts, ProjectionConfig(normalisation="none", subcolumns=1)),
                                  project_numpy(pts, RAW))  # fmt: skip
    with pytest.raises(ValueError, match="subcolumns"):
        ProjectionConfig(subcolumns=0)


HEIGHT = ProjectionConfig(normalisation="none", signal="height")


def test_height_signal_puts_the_highest_point_of_a_polar_cell_in_its_pixel():
    # rho 10 m at azimuth 0 (column 32), row floor(10 / 50 * 64) = 12; heights above 2 m below the sensor
    points = np.array([[10.0, 0.0, -1.0], [10.1, 0.0, 1.5], [10.15, 0.0, 0.3], [30.0, 0.0, 20.0]], np.float32)
    image = project_numpy(points, HEIGHT)
    assert image[12, 32] == pytest.approx(3.5)
    assert image[38, 32] == pytest.approx(8.0)  # clipped at height_span
    assert np.count_nonzero(image) == 2
    # the same cells in any order, and with many more points below the top one, hold the same value
    below = np.random.default_rng(0).uniform([-0.05, 0.0, -0.5], [0.05, 0.0, 0.5], (200, 3))
    denser = np.concatenate([points, points[:1] + below])
    np.testing.assert_array_equal(project_numpy(denser[::-1].astype(np.float32), HEIGHT), image)
    # fixed normalisation: height / span to [-1, 1], empty pixels -1
    official = project_numpy(points, ProjectionConfig(signal="height"))
    assert official[12, 32] == pytest.approx(3.5 / 8.0 * 2 - 1)
    assert official[0, 0] == -1.0


def test_height_signal_turns_by_column_rolls_and_drops_bad_points():
    rng = np.random.default_rng(4)
    points = rng.uniform([-40, -40, -2], [40, 40, 6], (5000, 3)).astype(np.float32)
    turn = 2 * math.pi / 64 * 5
    rot = np.array([[math.cos(turn), -math.sin(turn), 0], [math.sin(turn), math.cos(turn), 0], [0, 0, 1]])
    a = project_numpy(points, HEIGHT)
    b = project_numpy((points @ rot.T).astype(np.float32), HEIGHT)
    assert (np.roll(a, -5, 1) == b).mean() > 0.98  # a few points sit on a column border
    bad = np.concatenate([points, [[5.0, 0.0, np.nan], [np.nan, 1.0, 1.0], [0.0, 0.0, 3.0], [60.0, 0.0, 1.0]]])
    np.testing.assert_array_equal(project_numpy(bad.astype(np.float32), HEIGHT), a)
    for kwargs in ({"signal": "intensity"}, {"height_span": 0.0}, {"height_offset": float("inf")}):
        with pytest.raises(ValueError):
            ProjectionConfig(**kwargs)
