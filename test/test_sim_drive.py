"""Drives: determinism, revisits (same and reverse direction) from the poses, lanes, speeds, stops, spacing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from spherevlad_ros.sim import DriveStyle, simulate_drive


@pytest.fixture(scope="module")
def both():
    return simulate_drive("urban", "vlp16", seed=7, length=420.0, revisit="both", scan_spacing=2.0, render=False)


def _passes(drive, radius=4.0, min_sep=50.0):
    """Same- and opposite-direction revisits straight from positions and headings (not via drive.revisits)."""
    pos = drive.positions[:, :2]
    heading = np.arctan2(drive.poses[:, 1, 0], drive.poses[:, 0, 0])
    dist = np.array([f.distance for f in drive.frames])
    same = opposite = 0
    for j in range(len(pos)):
        earlier = np.flatnonzero(dist < dist[j] - min_sep)
        if earlier.size == 0:
            continue
        d = np.linalg.norm(pos[earlier] - pos[j], axis=1)
        close = earlier[d < radius]
        if close.size:
            c = np.cos(heading[close] - heading[j])
            same += int(np.any(c > 0.9))
            opposite += int(np.any(c < -0.9))
    return same, opposite


def test_revisit_both_passes_again_in_both_directions(both):
    same, opposite = _passes(both)
    assert same >= 10 and opposite >= 10
    pairs = both.revisits(radius=5.0, min_separation=50.0)
    assert any(s for _, _, s in pairs) and any(not s for _, _, s in pairs)
    assert both.metadata["length_driven_m"] == pytest.approx(420.0, abs=5.0)


@pytest.mark.parametrize(
    ("preset", "length", "mode"),
    [("suburban", 300.0, "same"), ("suburban", 300.0, "reverse"), ("campus", 900.0, "both"), ("urban", 1000.0, "same")],
)
def test_revisit_modes(preset, length, mode):
    drive = simulate_drive(preset, "hdl64", seed=8, length=length, revisit=mode, scan_spacing=3.0, render=False)
    same, opposite = _passes(drive)
    assert same >= 5 or mode == "reverse"
    assert opposite >= 5 or mode == "same"
    assert drive.metadata["length_driven_m"] == pytest.approx(length, abs=5.0)


def test_lanes_poses_and_spacing(both):
    poses = both.poses
    R = poses[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    # On the streets, 0..4 m off their centre lines, sensor at mounting height over the ground.
    centre = cKDTree(np.concatenate(both.world.roads.polylines))
    lateral, _ = centre.query(poses[:, :2, 3])
    assert lateral.max() < 4.6 and np.ptp(lateral) > 1.0
    ground = both.world.height(poses[:, 0, 3], poses[:, 1, 3])
    assert np.allclose(poses[:, 2, 3] - ground, both.sensor.mount_height, atol=0.05)
    steps = np.diff([f.distance for f in both.frames])
    assert steps.min() >= 2.0 - 1e-9
    stamps = both.stamps
    assert np.all(np.diff(stamps) > 0)


def test_speed_changes_and_stops():
    style = DriveStyle(stop_prob=1.0)
    drive = simulate_drive("urban", "vlp16", seed=9, length=200.0, revisit="none", style=style, render=False)
    traj = drive.trajectory
    assert traj.stops >= 1
    # Time at (almost) zero speed: several consecutive frames at the same place.
    steps = np.diff([f.distance for f in drive.frames])
    assert np.sum(steps < 0.01) >= 5
    moving = traj.speed[traj.speed > 1.0]
    assert moving.max() - moving.min() > 2.0


def test_deterministic_frames():
    kw = {"seed": 2, "length": 12.0, "revisit": "none", "world_size": 200.0, "motion_distortion": True}
    a = simulate_drive("campus", "vlp16", **kw)
    b = simulate_drive("campus", "vlp16", **kw)
    assert len(a.frames) == len(b.frames) > 10
    for fa, fb in zip(a.frames, b.frames, strict=True):
        assert fa.points.tobytes() == fb.points.tobytes()
        assert fa.times.tobytes() == fb.times.tobytes()
        assert fa.pose.tobytes() == fb.pose.tobytes() and fa.stamp == fb.stamp


def test_bad_arguments():
    with pytest.raises(ValueError, match="revisit"):
        simulate_drive(length=50.0, revisit="sideways")
    with pytest.raises(ValueError, match="length"):
        simulate_drive(length=-1.0)
    with pytest.raises(ValueError, match="frame_rate"):
        simulate_drive(length=50.0, frame_rate=0.0)


def test_very_short_revisiting_drive_and_absurd_length():
    d = simulate_drive("urban", "vlp16", seed=0, length=5.0, revisit="both", world_size=200.0, render=False)
    assert len(d) > 0
    with pytest.raises(ValueError, match="at most"):
        simulate_drive(length=1e9, render=False)
