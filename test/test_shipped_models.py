"""The shipped default models: they load on CPU, carry complete metadata, and beat untrained networks.

The held-out check simulates a small drive with same- and reverse-direction revisits (seed 4242, never used
in training), builds its submaps with the shared builder and scores Recall@1 of its natural revisits
(`training.validate.revisit_recall`: each revisit submap retrieves among the submaps more than 50 m of travel
before it; success within 5 m). Each shipped model must beat the mean Recall@1 of the same architecture with
random weights (seeds 0, 1, 2) by at least MARGIN.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spherevlad_ros.model import build_model, default_model_path, load_model

MARGIN = 0.15
"""Recall@1 (as a fraction) the trained model must gain over the mean of untrained networks on the test drive."""
UNTRAINED_SEEDS = (0, 1, 2)

REQUIRED_TRAINING_KEYS = ("command", "recipe", "data", "data_submaps", "record", "uses_kitti")


@pytest.fixture(autouse=True)
def _threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("name", ["spherevlad++", "spherevlad"])
def test_shipped_model_loads_with_complete_metadata(name: str) -> None:
    path = default_model_path(name)
    assert path.is_file(), f"{path} is not shipped (run `make model`)"
    assert path.stat().st_size < 5 * 1024 * 1024
    model = load_model(path, device="cpu")
    meta = model.metadata
    from pathlib import Path

    from spherevlad_ros.training.recipe import load_recipe
    from spherevlad_ros.training.run import ring_key_weight_of, ring_spectrum_of

    recipe = load_recipe(Path(__file__).resolve().parent.parent / "config" / "default_model.yaml")
    assert meta.get("ring_key_weight", 0.0) == ring_key_weight_of(recipe, name)  # what `make model` writes
    ring = 64 if meta.get("ring_key_weight", 0.0) > 0 else 0  # the ring key appends one value per row
    spectrum = ring_spectrum_of(recipe, name)
    assert model.ring_spectrum == spectrum
    ring += spectrum.dim if spectrum is not None else 0
    assert meta["name"] == name and meta["bandwidth"] == 32 and meta["descriptor_dim"] == 512 + ring
    assert meta["state_keys"] == list(build_model(name).state_dict().keys())  # official state_dict layout
    training = meta["training"]
    for key in REQUIRED_TRAINING_KEYS:
        assert key in training, key
    record = training["record"]
    assert record["steps"] > 0 and record["tuples_seen"] > 0 and record["train_seconds"] > 0
    assert training["data"] and all(src["submaps"] > 0 for src in training["data"])
    assert "untrained" not in training["command"]
    assert "metrics" in training
    d = model.encode_points(np.random.default_rng(0).uniform(-30, 30, (5000, 3)).astype(np.float32))
    assert d.shape == (512 + ring,) and math.isclose(float(np.linalg.norm(d)), 1.0, rel_tol=1e-4)


@pytest.fixture(scope="module")
def held_out_drive() -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Points, positions, headings and travelled distances of a held-out drive's submaps."""
    from spherevlad_ros.core.submaps import SubmapConfig, build_submaps
    from spherevlad_ros.sim.simulation import simulate_drive

    drive = simulate_drive("urban", "vlp16", seed=4242, length=300.0, revisit="both", scan_spacing=2.0)
    submaps = build_submaps(drive.frames, SubmapConfig())
    pos = np.array([s.pose[:3, 3] for s in submaps])
    return [s.points for s in submaps], pos, np.array([s.yaw for s in submaps]), np.array([s.distance for s in submaps])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["spherevlad++", "spherevlad"])
def test_shipped_model_beats_untrained_networks(name: str, held_out_drive) -> None:
    from spherevlad_ros.training.validate import revisit_recall

    clouds, pos, yaw, dist = held_out_drive
    loaded = load_model(default_model_path(name), device="cpu")
    # every network sees the panoramas of the shipped file's own projection
    pano = torch.from_numpy(np.stack([loaded.project(c) for c in clouds]))
    trained = revisit_recall(loaded.encode_panoramas(pano.unsqueeze(1)).numpy(), pos, yaw, dist)
    assert trained["n_same"] + trained["n_reverse"] >= 20
    untrained = []
    for seed in UNTRAINED_SEEDS:
        torch.manual_seed(seed)
        net = build_model(name).eval()
        with torch.no_grad():
            untrained.append(revisit_recall(net(pano.unsqueeze(1)).numpy(), pos, yaw, dist)["all"])
    assert trained["all"] >= float(np.mean(untrained)) + MARGIN, (trained, untrained)
