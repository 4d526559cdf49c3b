"""The evaluator's offset and density sweeps and the histogram floor, on the cheap synthetic drive."""

from __future__ import annotations

import numpy as np
import pytest

from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.evaluation.protocol import ProtocolConfig, prepare, run_protocol
from spherevlad_ros.evaluation.synthetic import synthetic_drive


@pytest.fixture(scope="module")
def sweeps():
    config = ProtocolConfig(
        window=9.0,
        radius=40.0,
        voxel_size=0.6,
        max_queries=6,
        sets=("offset", "density"),
        density_voxels=(0.6, 1.2, 0.0),
        snr_submaps=0,
        seed=2,
    )
    return config, prepare(synthetic_drive(step=3.0), config, progress=False)


def test_offset_sweep_moves_queries_by_exactly_the_offset(sweeps) -> None:
    config, data = sweeps
    names = {qs.name: qs for qs in data.query_sets}
    offsets = [names[f"offset_{o:g}"] for o in config.offset_sweep_m]
    for offset, qs in zip(config.offset_sweep_m, offsets, strict=True):
        src = np.array([data.database[i].pose for i in qs.source])
        rel = np.linalg.inv(src) @ qs.poses
        np.testing.assert_allclose(np.linalg.norm(rel[:, :2, 3], axis=1), offset, atol=1e-9)
        np.testing.assert_allclose(qs.yaw, offsets[0].yaw)  # the same yaws in every cell
    assert np.ptp(offsets[0].yaw) > 1.0


def test_density_sweep_voxelises_the_same_queries(sweeps) -> None:
    _, data = sweeps
    names = {qs.name: qs for qs in data.query_sets}
    cells = [names["density_0.6"], names["density_1.2"], names["density_raw"]]
    for qs in cells[1:]:
        np.testing.assert_allclose(qs.poses, cells[0].poses)
    counts = np.array([[len(p) for p in qs.points] for qs in cells])
    assert np.all(counts[2] > counts[0]) and np.all(counts[0] > counts[1])
    # The 0.6 m cell is what the database is made of: voxel centroids of the same raw points.
    db_counts = np.array([len(data.database[i].points) for i in cells[0].source])
    assert np.all(np.abs(counts[0] - db_counts) < 0.5 * db_counts)


def test_histogram_floor_reports_every_sweep(sweeps) -> None:
    config, data = sweeps
    report = run_protocol({"histogram": HistogramDescriptor(max_range=config.radius)}, data, config)
    entry = report["descriptors"]["histogram"]
    assert set(entry["recall_at_1_vs_offset"]) == {"0", "1", "2", "3"}
    assert set(entry["recall_at_1_vs_density"]) == {"0.6", "1.2", "raw"}
    assert entry["recall_at_1_vs_offset"]["0"] >= 0.5  # rotation invariant: yaw alone does not hurt it
