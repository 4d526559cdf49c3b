"""Replay: MCAP, sqlite3 and ROS 1 bags of the same drive give the same closures; the CLI writes its outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_pipeline_support import loop_drive, write_bag

from spherevlad_ros.cli import main as cli_main
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.replay import replay

SETTINGS = {
    "descriptor.backend": "scancontext",
    "odometry.deskew": False,  # the synthetic clouds carry times but are not motion-distorted
    "odometry.max_threads": 1,  # deterministic registration, so the three replays agree exactly
    "matching.exclude_recent_s": 5.0,
}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    frames = loop_drive(laps=1.1, step=2.0, density=0.08)
    return {
        s: write_bag(root / f"drive_{s}{'.bag' if s == 'ros1' else ''}", frames, s) for s in ("mcap", "sqlite3", "ros1")
    }


@pytest.fixture(scope="module")
def results(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    return {
        s: replay(bag, "/points", PipelineConfig.from_dict(SETTINGS), poses="/gt", out=out / s, progress=False)
        for s, bag in bags.items()
    }


def key(result):
    return [(c.query_id, c.match_id, round(c.query_stamp, 6), round(c.match_stamp, 6)) for c in result.candidates]


def test_three_bag_formats_give_the_same_closures(results):
    mcap = results["mcap"]
    assert len(mcap.candidates) >= 3, "the loop must be closed"
    for storage in ("sqlite3", "ros1"):
        other = results[storage]
        assert key(other) == key(mcap), storage
        for a, b in zip(mcap.candidates, other.candidates, strict=True):
            np.testing.assert_allclose(a.relative_pose, b.relative_pose, atol=1e-6)
        assert other.scans == mcap.scans and other.unreadable == 0


def test_replay_reports_precision_recall_and_writes_files(results):
    res = results["mcap"]
    ev = res.evaluation
    assert ev["precision"] == 1.0 and ev["recall"] > 0.5 and ev["positives"] >= 3
    assert res.ate["ate_after_m"] < 0.5
    names = {f.name for f in res.files}
    assert {"closures.csv", "closures.json", "summary.json", "trajectory.png", "database"} <= names
    out = res.files[0].parent
    rows = (out / "closures.csv").read_text().splitlines()
    assert len(rows) == len(res.candidates) + 1 and rows[0].startswith("query_id,match_id,query_stamp")
    records = json.loads((out / "closures.json").read_text())
    assert all(r["correct"] for r in records)
    # Every closure also carries a right relative pose (checked against the ground truth's submap frames).
    assert ev["constraints_ok"] == len(res.candidates), [
        (r["translation_error_m"], r["yaw_error_deg"]) for r in records
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["evaluation"]["precision"] == 1.0
    assert (out / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_replay_with_prior_database_in_localisation_mode(results, bags, tmp_path, capsys):
    """Second session: localise against the first replay's database; the same places are recognised."""
    prior = results["mcap"].files[0].parent / "database"
    args = [f"--set={k}={v}" for k, v in SETTINGS.items()]
    code = cli_main(
        [
            *("replay", str(bags["sqlite3"]), "--topic", "/points", "--poses", "/gt", "--database", str(prior)),
            *("--localisation", "--out", str(tmp_path / "loc"), "--no-progress", *args),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    records = json.loads((tmp_path / "loc" / "closures.json").read_text())
    assert len(records) >= 8  # nearly every submap is recognised in the prior map
    assert all(r["match_session"] != "" for r in records)
    summary = json.loads((tmp_path / "loc" / "summary.json").read_text())
    assert summary["stats"]["database_size"] == results["mcap"].stats["database_size"]  # nothing added


def test_cli_replay_errors_are_clear(tmp_path, capsys):
    assert cli_main(["replay", str(tmp_path / "nope"), "--no-progress"]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["replay", str(tmp_path), "--set", "bogus.key=1", "--no-progress"]) == 1
    assert "bogus.key" in capsys.readouterr().err


def test_ground_truth_from_tum_and_kitti_files(tmp_path):
    from scipy.spatial.transform import Rotation

    from spherevlad_ros.replay import GroundTruth

    frames = loop_drive(laps=0.05, step=2.0, density=0.01)
    stamps = np.array([f.stamp for f in frames])
    poses = np.array([f.pose for f in frames])
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    tum = tmp_path / "gt.tum"
    np.savetxt(tum, np.c_[stamps, poses[:, :3, 3], q], fmt="%.9f")
    kitti = tmp_path / "gt.txt"
    np.savetxt(kitti, poses[:, :3, :].reshape(-1, 12), fmt="%.9f")
    mid = (stamps[:-1] + stamps[1:]) / 2
    a = GroundTruth.from_spec(str(tum), tmp_path).at(mid)
    np.testing.assert_allclose(a[:, :3, 3], (poses[:-1, :3, 3] + poses[1:, :3, 3]) / 2, atol=1e-6)
    by_order = GroundTruth.from_spec(str(kitti), tmp_path)
    by_order.scan_stamps = stamps
    np.testing.assert_allclose(by_order.at(stamps), poses, atol=1e-6)
    with pytest.raises(ValueError, match="neither"):
        GroundTruth.from_spec(str(tmp_path / "missing.txt"), tmp_path)
