"""The shipped default models: they load on CPU, carry complete metadata, and beat an untrained network.

The held-out check simulates a small drive (a seed, preset and sensor never used in training), builds its
submaps with the shared builder and queries each submap, turned by a random yaw and moved by up to 2 m
(re-cropped from the drive's map), against the unturned database. Recall@1 of the shipped SphereVLAD++ must
exceed an untrained SphereVLAD++ (same architecture, random weights) by at least MARGIN.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spherevlad_ros.model import build_model, default_model_path, load_model
from spherevlad_ros.model.projection import ProjectionConfig, project_numpy

MARGIN = 0.10
"""Recall@1 points (as a fraction) the trained model must gain over the untrained one on the test drive."""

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
    assert meta["name"] == name and meta["bandwidth"] == 32 and meta["descriptor_dim"] == 512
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
    assert d.shape == (512,) and math.isclose(float(np.linalg.norm(d)), 1.0, rel_tol=1e-4)


def _held_out_queries() -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray], np.ndarray]:
    """Database submaps and yaw / translation perturbed queries of a small held-out simulated drive."""
    from spherevlad_ros.sim.simulation import simulate_drive
    from spherevlad_ros.submaps import SubmapConfig, build_submaps, crop_radius, voxel_downsample
    from spherevlad_ros.training.augment import transform_points

    drive = simulate_drive("suburban", "vlp16", seed=4242, length=240.0, revisit="none", scan_spacing=2.0)
    big = build_submaps(drive.frames, SubmapConfig(spacing=5.0, radius=53.0))
    rng = np.random.default_rng(0)
    db, queries, q_pos = [], [], []
    for s in big:
        db.append(voxel_downsample(crop_radius(s.points, 50.0), 0.4))
        shift = rng.uniform(-2.0, 2.0, 2)
        moved = transform_points(s.points, rng.uniform(0, 2 * np.pi), shift)
        queries.append(voxel_downsample(crop_radius(moved, 50.0), 0.4))
        q_pos.append(s.pose[:2, 3] + s.pose[:2, :2] @ shift)
    db_pos = np.array([s.pose[:2, 3] for s in big])
    return db, db_pos, queries, np.array(q_pos)


def _recall_at_1(encode, db, db_pos, queries, q_pos, radius: float = 5.0) -> float:
    d_db = encode(db)
    d_q = encode(queries)
    nearest = np.argmin(((d_q[:, None] - d_db[None]) ** 2).sum(-1), axis=1)
    return float(np.mean(np.linalg.norm(db_pos[nearest] - q_pos, axis=1) <= radius))


@pytest.mark.slow
def test_shipped_spherevlad_pp_beats_an_untrained_network() -> None:
    db, db_pos, queries, q_pos = _held_out_queries()
    assert len(db) >= 30
    trained = load_model(default_model_path("spherevlad++"), device="cpu")
    r_trained = _recall_at_1(trained.encode_batch, db, db_pos, queries, q_pos)
    torch.manual_seed(0)
    net = build_model("spherevlad++").eval()
    cfg = ProjectionConfig()

    def untrained(clouds: list[np.ndarray]) -> np.ndarray:
        with torch.no_grad():
            pano = torch.from_numpy(np.stack([project_numpy(c, cfg) for c in clouds])).unsqueeze(1)
            return net(pano).numpy()

    r_untrained = _recall_at_1(untrained, db, db_pos, queries, q_pos)
    assert r_trained >= r_untrained + MARGIN, (r_trained, r_untrained)
