"""SphereVladDescriptor: the Descriptor interface on a model file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.errors import ModelFileError, PointCloudError
from spherevlad_ros.model import (
    ProjectionConfig,
    build_model,
    default_model_path,
    export_model,
    export_untrained_model,
    load_model,
)

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("descriptor") / "spherevlad.pt"
    export_untrained_model(path, "spherevlad", seed=1, bandwidth=16)
    return path


def test_descriptor_interface(model_path):
    descriptor = SphereVladDescriptor(model_path, device="cpu")
    assert isinstance(descriptor, Descriptor)
    assert descriptor.name == "spherevlad" and descriptor.dim == 512
    assert descriptor.identity == load_model(model_path, device="cpu").identity
    rng = np.random.default_rng(0)
    clouds = [rng.uniform(-30, 30, size=(2000, 3)).astype(np.float32) for _ in range(3)]
    rows = descriptor.compute_batch(clouds)
    assert rows.shape == (3, 512) and rows.dtype == np.float32
    one = descriptor.compute(clouds[1])
    np.testing.assert_allclose(one, rows[1], rtol=1e-5, atol=1e-6)
    distances = descriptor.distance(one, rows)
    assert distances.dtype == np.float64 and distances.shape == (3,)
    assert distances[1] < 1e-5 and (distances[[0, 2]] > distances[1]).all()
    np.testing.assert_allclose(distances, np.linalg.norm(rows - one, axis=1), rtol=1e-6)
    assert descriptor.distance(one, np.zeros((0, 512), np.float32)).shape == (0,)
    with pytest.raises(ValueError):
        descriptor.distance(one, rows[:, :100])
    with pytest.raises(PointCloudError):
        descriptor.compute(np.zeros((3, 2), np.float32))


def test_descriptor_from_loaded_model(model_path):
    model = load_model(model_path, device="cpu")
    assert SphereVladDescriptor(model).model is model


def test_missing_default_model_is_a_clear_error():
    if default_model_path().is_file():
        assert SphereVladDescriptor(device="cpu").name == "spherevlad++"
    else:
        with pytest.raises(ModelFileError, match="not installed"):
            SphereVladDescriptor()


def test_identity_covers_weights_and_projection(model_path, tmp_path):
    torch.manual_seed(2)  # the fixture's file holds seed 1
    net = build_model("spherevlad", 16)
    export_model(net, tmp_path / "r50.pt", name="spherevlad", projection=ProjectionConfig(16, 50.0))
    export_model(net, tmp_path / "r80.pt", name="spherevlad", projection=ProjectionConfig(16, 80.0))
    a, b = load_model(tmp_path / "r50.pt", device="cpu"), load_model(tmp_path / "r80.pt", device="cpu")
    assert a.sha256 == b.sha256 and a.identity != b.identity
    assert SphereVladDescriptor(a).identity != SphereVladDescriptor(load_model(model_path, device="cpu")).identity
