"""Viewpoint invariance on real KITTI scans: yaw rotations barely move the descriptor, places do.

Stated margin: the largest rotated-vs-unrotated distance must be at most MARGIN times the smallest
distance between scans of different sequences (MARGIN = 0.25 for random weights, 0.5 for trained ones).
"""

from __future__ import annotations

import numpy as np
import pytest

from spherevlad_ros.model import default_model_path, export_untrained_model, load_model

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
SEQUENCES = ("00", "01", "02", "03", "04", "05")


@pytest.fixture(scope="module")
def scans(kitti_root) -> list[np.ndarray]:
    out = []
    for seq in SEQUENCES:
        path = kitti_root / seq / "velodyne" / "000000.bin"
        out.append(np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].copy())
    return out


def rotate_z(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    return points @ rotation.T


def viewpoint_ratio(model, scans: list[np.ndarray], angles_per_scan: int = 2) -> tuple[float, float, float]:
    """(max rotated distance, min cross-sequence distance, their ratio)."""
    rng = np.random.default_rng(0)
    base = model.encode_batch(scans)
    rotated_clouds, owners = [], []
    for i, scan in enumerate(scans):
        for angle in rng.uniform(0.0, 2.0 * np.pi, size=angles_per_scan):
            rotated_clouds.append(rotate_z(scan, float(angle)))
            owners.append(i)
    rotated = model.encode_batch(rotated_clouds)
    d_rot = np.linalg.norm(rotated - base[owners], axis=1).max()
    pairwise = np.linalg.norm(base[:, None] - base[None], axis=2)
    d_cross = pairwise[~np.eye(len(scans), dtype=bool)].min()
    return float(d_rot), float(d_cross), float(d_rot / d_cross)


def test_random_weights_are_viewpoint_invariant(scans, tmp_path):
    export_untrained_model(tmp_path / "random.pt", "spherevlad++", seed=0)
    d_rot, d_cross, ratio = viewpoint_ratio(load_model(tmp_path / "random.pt", device="cpu"), scans)
    assert ratio < 0.25, f"rotated {d_rot:.4f} vs cross-sequence {d_cross:.4f}"


@pytest.mark.parametrize("name", ["spherevlad++", "spherevlad"])
def test_trained_weights_are_viewpoint_invariant(scans, name):
    path = default_model_path(name)
    if not path.is_file():
        pytest.skip(f"{path} is not shipped yet")
    d_rot, d_cross, ratio = viewpoint_ratio(load_model(path, device="cpu"), scans)
    assert ratio < 0.5, f"rotated {d_rot:.4f} vs cross-sequence {d_cross:.4f}"
