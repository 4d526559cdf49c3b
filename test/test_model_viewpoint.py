"""Viewpoint invariance on real KITTI scans: yaw rotations barely move the descriptor, places do.

Stated margins (first scan of each of the six kitti_mini sequences, three random yaw angles in [0, 2 pi) each):

- random weights (official initialisation, seed 0): median rotated-vs-unrotated distance below 0.25 x the
  median distance between different sequences (measured: 0.007 vs 0.236, ratio 0.03); rotations by multiples
  of 90 degrees (exact on the point coordinates, whole columns of the panorama) leave it unchanged (< 1e-5).
  Random NetVLAD assignments are nearly hard, so a few rotations flip clusters: the maximum is not bounded.
- trained weights (the shipped files, skipped until they exist): median ratio below 0.5 and at least 90 % of
  the rotated scans retrieve their own unrotated scan as nearest neighbour. Rotations by multiples of 45
  degrees (the alpha step of the last SO(3) grid, b = 4) are exact; in between, trained features alias, so
  the margin is much smaller than with random weights: intermediate checkpoints measured median 0.28 vs 0.74
  (ratio 0.38, spherevlad++ step 1350) and 0.25 vs 0.73 (0.34, spherevlad step 1625), recall 17/18 each.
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


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("viewpoint") / "random.pt"
    export_untrained_model(path, "spherevlad++", seed=0)
    return load_model(path, device="cpu")


def rotate_z(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    return points @ rotation.T


def viewpoint_stats(model, scans: list[np.ndarray], angles_per_scan: int = 3) -> dict[str, float]:
    rng = np.random.default_rng(0)
    base = model.encode_batch(scans)
    clouds, owners = [], []
    for i, scan in enumerate(scans):
        for angle in rng.uniform(0.0, 2.0 * np.pi, size=angles_per_scan):
            clouds.append(rotate_z(scan, float(angle)))
            owners.append(i)
    rotated = model.encode_batch(clouds)
    d_rot = np.linalg.norm(rotated - base[owners], axis=1)
    cross = np.linalg.norm(base[:, None] - base[None], axis=2)[~np.eye(len(scans), dtype=bool)]
    nearest = np.linalg.norm(rotated[:, None] - base[None], axis=2).argmin(axis=1)
    return {
        "rot_median": float(np.median(d_rot)),
        "rot_max": float(d_rot.max()),
        "cross_median": float(np.median(cross)),
        "cross_min": float(cross.min()),
        "ratio": float(np.median(d_rot) / np.median(cross)),
        "recall@1": float(np.mean(nearest == np.array(owners))),
    }


def test_quarter_turns_are_exactly_invariant(random_model, scans):
    base = random_model.encode_batch(scans[:2])
    clouds = scans[:2]
    for _ in range(3):
        clouds = [np.column_stack([-c[:, 1], c[:, 0], c[:, 2]]) for c in clouds]  # +90 degrees, exact
        np.testing.assert_allclose(random_model.encode_batch(clouds), base, atol=1e-5)


def test_random_weights_are_viewpoint_invariant(random_model, scans):
    stats = viewpoint_stats(random_model, scans)
    assert stats["ratio"] < 0.25, stats


@pytest.mark.parametrize("name", ["spherevlad++", "spherevlad"])
def test_trained_weights_are_viewpoint_invariant(scans, name):
    path = default_model_path(name)
    if not path.is_file():
        pytest.skip(f"{path} is not shipped yet")
    stats = viewpoint_stats(load_model(path, device="cpu"), scans)
    assert stats["ratio"] < 0.5, stats
    assert stats["recall@1"] >= 0.9, stats
