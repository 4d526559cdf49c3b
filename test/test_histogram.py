"""The range/height histogram floor: unit norm, exactly invariant to yaw, tells places apart, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from spherevlad_ros.core.geometry import transform_points, yaw_matrix
from spherevlad_ros.core.submaps import crop_radius
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.errors import PointCloudError
from spherevlad_ros.evaluation.synthetic import synthetic_world


def _cloud(world: np.ndarray, x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    T = yaw_matrix(yaw)
    T[:2, 3] = [x, y]
    return crop_radius(transform_points(world, np.linalg.inv(T)), 50.0)


def test_histogram_is_a_yaw_invariant_unit_descriptor() -> None:
    desc = HistogramDescriptor()
    assert isinstance(desc, Descriptor) and desc.dim == 240 and desc.identity.startswith("histogram:")
    world = synthetic_world(seed=0)
    base = desc.compute(_cloud(world, 0.0, 0.0))
    assert base.shape == (desc.dim,) and base.dtype == np.float32
    assert np.linalg.norm(base) == pytest.approx(1.0, rel=1e-5)
    rotated = desc.compute_batch([_cloud(world, 0.0, 0.0, yaw) for yaw in np.linspace(0.3, 6.0, 5)])
    # Only points within float rounding of a range-bin edge may change bins.
    assert desc.distance(base, rotated).max() < 0.02
    other = desc.compute(_cloud(world, 45.0, -40.0))
    assert desc.distance(base, other[None])[0] > 5 * desc.distance(base, rotated).max()


def test_histogram_edge_cases() -> None:
    desc = HistogramDescriptor()
    assert not desc.compute(np.zeros((0, 3), np.float32)).any()
    assert desc.compute_batch([]).shape == (0, desc.dim)
    with pytest.raises(PointCloudError):
        desc.compute(np.zeros((5, 2), np.float32))
    with pytest.raises(ValueError):
        HistogramDescriptor(range_bins=0)
    with pytest.raises(ValueError):
        desc.distance(np.zeros(desc.dim), np.zeros((3, 7)))


def test_histogram_is_a_pipeline_backend() -> None:
    from spherevlad_ros.core.backend import make_descriptor
    from spherevlad_ros.core.config import DescriptorConfig

    desc, trained = make_descriptor(DescriptorConfig(backend="histogram"))
    assert isinstance(desc, HistogramDescriptor) and trained
