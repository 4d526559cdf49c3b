"""KISS-ICP tracks a simulated HDL-64 drive as it tracks real data: end-point error under 2 % of the distance."""

from __future__ import annotations

import numpy as np
import pytest

from spherevlad_ros.sim import simulate_drive


def _track(drive, deskew: bool) -> np.ndarray:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()  # defaults; voxel size resolved as KISS-ICP's own pipeline does
    config.mapping.voxel_size = config.data.max_range / 100.0
    config.data.deskew = deskew
    odometry = KissICP(config)
    poses = []
    for frame in drive.frames:
        # KISS-ICP wants per-point times normalised over the sweep.
        odometry.register_frame(frame.points[:, :3].astype(np.float64), frame.times / drive.sensor.period)
        poses.append(odometry.last_pose.copy())
    return np.stack(poses)


@pytest.mark.slow
def test_kiss_icp_drift_under_two_percent():
    drive = simulate_drive("urban", "hdl64", seed=7, length=40.0, revisit="none")
    estimate = _track(drive, deskew=False)
    truth = np.linalg.inv(drive.poses[0]) @ drive.poses
    errors = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    travelled = drive.frames[-1].distance
    assert travelled > 35.0
    print(f"KISS-ICP max error {errors.max():.3f} m over {travelled:.1f} m")
    assert errors.max() < 0.02 * travelled
