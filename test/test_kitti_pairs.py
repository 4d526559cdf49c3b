"""The one real reverse-direction revisit in ../shared/data/kitti_pairs/08: frame 1500 drives back past frame 720.

The folder holds the two HDL-64 scans (velodyne/000720.bin, 001500.bin), their ground-truth poses (poses.txt:
the frame number, then KITTI's 12 camera-frame numbers) and calib.txt (Tr: LiDAR -> camera). The two poses are
2.5 m apart with headings 149 deg apart. Each frame's submap is its one scan in its gravity-aligned frame, cut
and voxelised by the shared submap code (`accumulate`, SubmapConfig defaults: 50 m, 0.4 m voxels).

Distractors, all of ../shared/data/kitti_mini (sequences 00-05): every scan as a single-scan submap made the
same way (the same kind of input as the pair), and the builder's accumulated submaps (`build_submaps`).
The check: the 1500 submap's nearest neighbour among the 720 submap and the distractors is the 720 submap.

Measured (descriptor distance from 1500 to 720, and to the nearest distractor): shipped SphereVLAD++ (round 7:
SphereVLAD's weights fine-tuned with attention; height signal, invariant, 4-slice, canonical yaw; the ring key and
the ring spectrum appended) 0.309, 0.376 (03/scan 5); the same weights alone 0.283, 0.371, with the ring key only
0.201, 0.265; shipped SphereVLAD (round 6's weights; the ring key and the ring spectrum appended) 0.327,
0.364 (03/scan 5), its weights alone 0.340, but 03/scan 6 at 0.302; Scan Context 0.224, 0.346
(03/submap 2); histogram 0.202, 0.324 (00/scan 7). Earlier files: round 6's SphereVLAD++ 0.306 against 0.322;
the range-signal files SphereVLAD++ 0.170 against 0.198, SphereVLAD 0.493 against 0.587.
The pair is for testing only, never for training.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import KITTI, SHARED, require

from spherevlad_ros.core.geometry import gravity_aligned
from spherevlad_ros.core.submaps import SubmapConfig, accumulate, build_submaps
from spherevlad_ros.evaluation.protocol import distance_matrix
from spherevlad_ros.io.datasets import KittiDataset, read_kitti_calib_tr, read_scan

pytestmark = [pytest.mark.shared, pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")]
PAIR = SHARED / "data" / "kitti_pairs" / "08"
FRAMES = (720, 1500)
SEQUENCES = ("00", "01", "02", "03", "04", "05")


def _single_scan_submap(points: np.ndarray, pose: np.ndarray, config: SubmapConfig) -> np.ndarray:
    return accumulate([(points[:, :3], pose)], gravity_aligned(pose), config)


@pytest.fixture(scope="module")
def clouds() -> dict[str, list]:
    """The 720 and 1500 submaps, and the distractor submaps."""
    require(PAIR)
    require(KITTI)
    config = SubmapConfig()
    rows = np.loadtxt(PAIR / "poses.txt", ndmin=2)
    Tr = read_kitti_calib_tr(PAIR / "calib.txt")
    pair = {}
    for row in rows:
        P = np.eye(4)
        P[:3, :4] = row[1:].reshape(3, 4)
        frame = int(row[0])
        scan = read_scan(PAIR / "velodyne" / f"{frame:06d}.bin")
        pair[frame] = _single_scan_submap(scan, np.linalg.inv(Tr) @ P @ Tr, config)
    assert sorted(pair) == list(FRAMES)
    database, labels = [pair[720]], ["08/720"]
    for seq in SEQUENCES:
        frames = list(KittiDataset(KITTI, seq))
        database += [_single_scan_submap(f.points, f.pose, config) for f in frames]
        labels += [f"{seq}/scan {i}" for i in range(len(frames))]
        submaps = build_submaps(frames, config)
        database += [s.points for s in submaps]
        labels += [f"{seq}/submap {s.id}" for s in submaps]
    return {"query": [pair[1500]], "database": database, "labels": labels}


def _descriptor(name: str):
    if name == "scancontext":
        from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor

        return ScanContextDescriptor()
    if name == "histogram":
        from spherevlad_ros.descriptors.histogram import HistogramDescriptor

        return HistogramDescriptor()
    from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
    from spherevlad_ros.model import default_model_path

    path = default_model_path(name)
    if not path.is_file():
        pytest.skip(f"{path} is not installed (run `make model`)")
    return SphereVladDescriptor(path, device="cpu")


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        "spherevlad++",
        "spherevlad",
        "scancontext",
        "histogram",
    ],
)
def test_reverse_revisit_finds_frame_720(name: str, clouds) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        desc = _descriptor(name)
        query = desc.compute_batch(clouds["query"])
        database = desc.compute_batch(clouds["database"])
    finally:
        torch.set_num_threads(threads)
    d = distance_matrix(desc, query, database)[0]
    nearest = int(np.argmin(d))
    other = 1 + int(np.argmin(d[1:]))
    assert nearest == 0, f"{name}: 1500 -> 720 at {d[0]:.3f}, nearest {clouds['labels'][nearest]} at {d[nearest]:.3f}"
    print(f"{name}: 1500 -> 720 at {d[0]:.3f}, nearest distractor {clouds['labels'][other]} at {d[other]:.3f}")
