"""Median time of read_cloud on a 120k-point HDL-64 cloud (Velodyne layout x,y,z,intensity,ring,time), one core.

Uses KITTI sequence 00 scans from ../shared when present (padded to 120k points), else a synthetic sweep.
Run: taskset -c 0 .venv/bin/python bench/pointcloud.py (one core; numpy only, no torch).
Page faults per call show glibc returning freed heap to the kernel between calls (see MALLOC_TRIM_THRESHOLD_);
on a loaded machine they can dominate. Wall-clock medians also count time the scheduler gives to other
processes; the CPU-time median (thread_time) is the figure that load does not inflate (caches still do).
"""

from __future__ import annotations

import os
import resource
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from spherevlad_ros.io.pointcloud import make_cloud_structured, read_cloud

N = 120_000
VELODYNE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)


def hdl64_points() -> tuple[np.ndarray, str]:
    """(N,) structured HDL-64 sweep: a real KITTI scan if available, else synthetic rings."""
    scan = Path(__file__).resolve().parent.parent.parent / "shared/data/kitti_mini/sequences/00/velodyne/000000.bin"
    rng = np.random.default_rng(0)
    if scan.exists():
        xyzi = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
        xyzi = np.resize(xyzi, (N, 4))
        source = f"KITTI {scan.name} resized to {N}"
    else:
        az = rng.uniform(0, 2 * np.pi, N)
        el = np.deg2rad(rng.uniform(-24.8, 2.0, N))
        r = rng.uniform(2, 80, N)
        xyzi = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el), rng.random(N)], 1)
        source = "synthetic"
    points = np.zeros(N, dtype=VELODYNE)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        points[name] = xyzi[:, k]
    points["ring"] = rng.integers(0, 64, N)
    points["time"] = np.sort(rng.uniform(0, 0.1, N))
    points["x"][::1000] = np.nan  # drivers emit NaN for no return; exercise the removal path
    return points, source


def main() -> None:
    points, source = hdl64_points()
    dense = points.copy()
    dense["x"][::1000] = dense["y"][::1000]
    for flavour in ("rclpy", "rosbags"):
        for label, cloud in (("0.1% NaN", points), ("dense", dense)):
            msg = make_cloud_structured(cloud, stamp=1.7e9, flavour=flavour)
            for _ in range(20):
                read_cloud(msg)
            times, cpu = [], []
            faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(300):
                c0, t0 = time.thread_time(), time.perf_counter()
                read_cloud(msg)
                times.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
            faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / 300
            ms = np.array(times) * 1e3
            print(
                f"read_cloud {flavour:7s} {N} pts ({source}, point_step 22, {label:8s}): "
                f"median {statistics.median(ms):.3f} ms, min {ms.min():.3f} ms, p90 {np.percentile(ms, 90):.3f} ms, "
                f"CPU-time median {statistics.median(cpu) * 1e3:.3f} ms, "
                f"{faults:.0f} page faults/call (target: median < 2 ms)"
            )
    t0 = time.perf_counter()
    for _ in range(20):
        make_cloud_structured(points, stamp=1.7e9, flavour="rclpy")
    print(f"make_cloud_structured rclpy {N} pts: mean {(time.perf_counter() - t0) / 20 * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
