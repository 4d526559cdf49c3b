"""SNR diagnostic and cluster-assignment histogram."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spherevlad_ros.model import export_untrained_model, load_model
from spherevlad_ros.model.snr import assignment_statistics, model_statistics, plot_assignment_histogram

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")


def test_statistics_of_known_assignments():
    k, n = 32, 100
    a = torch.zeros(2, k, n)
    a[:, 0, :60] = 1.0  # 60 % of features to cluster 0
    a[:, 1, 60:99] = 1.0  # 39 % to cluster 1
    a[:, 2, 99] = 1.0  # 1 % to cluster 2: below the 1/64 threshold
    report = assignment_statistics(a)
    assert report.num_features == 2 * n and report.num_clusters == k
    np.testing.assert_allclose(report.hard_fraction[:3], [0.6, 0.39, 0.01])
    assert report.hard_fraction.sum() == pytest.approx(1.0) and report.soft_fraction.sum() == pytest.approx(1.0)
    assert report.n_active == 2 and report.snr == pytest.approx(2 / 30)
    assert assignment_statistics(a, min_share=0.005).n_active == 3
    uniform = assignment_statistics(torch.eye(k).repeat(1, 3))
    assert uniform.n_active == k and uniform.snr == float("inf")
    with pytest.raises(ValueError):
        assignment_statistics(torch.zeros(1, k, 0))


def test_model_statistics_and_plot(tmp_path):
    path = tmp_path / "m.pt"
    export_untrained_model(path, "spherevlad++", seed=0, bandwidth=16)
    model = load_model(path, device="cpu")
    rng = np.random.default_rng(0)
    clouds = [rng.uniform(-40, 40, size=(3000, 3)).astype(np.float32) for _ in range(5)]
    report = model_statistics(model, clouds, batch_size=2)
    assert report.num_features == 5 * (16 // 4) ** 3
    assert 1 <= report.n_active <= 32 and report.summary()["active"] == report.n_active
    out = plot_assignment_histogram({"a": report, "b": report}, tmp_path / "plots" / "hist.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError):
        model_statistics(model, [])
