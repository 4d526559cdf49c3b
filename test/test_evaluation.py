"""Evaluator: recall definitions, oracle / random descriptors, the paper's query sets, revisits, real KITTI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spherevlad_ros.core.geometry import yaw_of
from spherevlad_ros.descriptors.base import L2Distances
from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.errors import ConfigError
from spherevlad_ros.evaluation.metrics import (
    chance_recall,
    first_correct_ranks,
    one_percent_n,
    recall_from_distances,
)
from spherevlad_ros.evaluation.protocol import (
    ProtocolConfig,
    distance_matrix,
    encode,
    evaluate_descriptor,
    find_revisits,
    perturbation,
    prepare,
    requery_from_map,
    run_protocol,
    score,
    strip_private,
)
from spherevlad_ros.evaluation.synthetic import synthetic_drive

# ---------------------------------------------------------------- metrics


def test_recall_definitions_by_hand():
    d = np.array([[0.1, 0.5, 0.9, 0.2], [0.3, 0.1, 0.2, 0.4], [0.5, 0.5, 0.1, 0.7]])
    pos = np.array([[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], dtype=bool)
    r = recall_from_distances(d, pos, max_n=4)
    # Query 0 correct at rank 0, query 1 at rank 2, query 2 has no true match (skipped).
    np.testing.assert_allclose(r.recall, [0.5, 0.5, 1.0, 1.0])
    assert r.num_queries == 2 and r.num_without_match == 1 and r.database_size == 4
    assert r.recall_1pct == 0.5  # N = max(1, round(4 / 100)) = 1


def test_one_percent_threshold():
    assert one_percent_n(50) == 1
    assert one_percent_n(149) == 1
    assert one_percent_n(151) == 2
    assert one_percent_n(1000) == 10
    m = 300  # N = 3
    d = np.tile(np.arange(m, dtype=float), (3, 1))
    pos = np.zeros((3, m), bool)
    pos[0, 1], pos[1, 3], pos[2, 0] = True, True, True  # ranks 1, 3, 0
    r = recall_from_distances(d, pos)
    assert r.recall_1pct == pytest.approx(2 / 3)
    assert r.recall[0] == pytest.approx(1 / 3)
    # Excluded entries (+inf) count neither for ranking nor for the database size of Recall@1%.
    d[:, 150:] = np.inf
    assert recall_from_distances(d, pos).recall_1pct == pytest.approx(2 / 3)  # N = round(1.5) = 2
    d[:, 120:] = np.inf
    assert recall_from_distances(d, pos).recall_1pct == pytest.approx(1 / 3)  # N = 1


def test_ranks_ties_and_exclusions():
    d = np.array([[0.2, 0.2, 0.2], [np.inf, 0.5, 0.1]])
    pos = np.array([[0, 1, 1], [1, 0, 0]], dtype=bool)
    ranks = first_correct_ranks(d, pos)
    assert ranks[0] == 1  # ties broken by database order
    assert ranks[1] == 3  # its only match is excluded
    r = recall_from_distances(d, pos)
    assert r.num_queries == 1 and r.num_without_match == 1
    with pytest.raises(ValueError):
        recall_from_distances(d, pos[:, :2])


def test_oracle_scores_100_and_random_near_chance():
    rng = np.random.default_rng(0)
    db_pos = np.c_[np.arange(0, 1000, 5.0), np.zeros(200)]
    q_pos = db_pos[rng.integers(0, 200, 2000)] + rng.uniform(-3, 3, (2000, 2))
    gap = np.linalg.norm(q_pos[:, None] - db_pos[None], axis=2)
    pos = gap <= 5.0
    oracle = recall_from_distances(gap, pos)
    np.testing.assert_allclose(oracle.recall, 1.0)
    assert oracle.recall_1pct == 1.0
    rand = recall_from_distances(rng.random(gap.shape), pos)
    for n in (1, 5, 25):
        chance = np.mean([chance_recall(n, int(p), 200) for p in pos.sum(axis=1)])
        assert rand.recall[n - 1] == pytest.approx(chance, abs=0.025)
    assert chance_recall(1, 2, 200) == pytest.approx(0.01)


# ---------------------------------------------------------------- protocol


@pytest.fixture(scope="module")
def drive_data():
    frames = synthetic_drive(step=3.0)
    config = ProtocolConfig(window=9.0, radius=40.0, voxel_size=0.6, max_queries=16, seed=3)
    return frames, config, prepare(frames, config, progress=False)


def test_query_sets_follow_the_paper(drive_data):
    _, config, data = drive_data
    names = {qs.name: qs for qs in data.query_sets}
    assert {"perturbed", "revisits_same", "revisits_reverse"} <= set(names)
    assert [n for n in names if n.startswith("sweep_")] == [f"sweep_{y:g}" for y in range(0, 181, 15)]
    spacing = np.diff([s.distance for s in data.database])
    assert np.all(spacing[:-1] >= 5.0) and np.median(spacing) < 6.5
    for name, qs in names.items():
        if name.startswith(("revisits", "offset")):  # offsets: test_evaluation_sweeps.py
            continue
        src = np.array([data.database[i].pose for i in qs.source])
        rel = np.linalg.inv(src) @ qs.poses
        offset = rel[:, :2, 3]
        yaw = np.rad2deg(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))
        np.testing.assert_allclose(np.rad2deg(qs.yaw), yaw, atol=1e-9)
        if name == "perturbed":
            assert np.abs(offset).max() <= 3.0 and np.abs(yaw).max() <= 30.0
            assert np.abs(offset).max() > 1.0 and np.abs(yaw).max() > 5.0  # actually random
        else:
            assert np.abs(offset).max() <= 1.0
            np.testing.assert_allclose(np.mod(yaw, 360.0), float(name[len("sweep_") :]) % 360, atol=1e-6)
        for pts in qs.points:
            assert len(pts) > 100 and np.linalg.norm(pts, axis=1).max() <= config.radius + 1e-3


def test_requery_from_map_is_rigid_motion():
    rng = np.random.default_rng(0)
    source = rng.uniform(-30, 30, (2000, 3)).astype(np.float32)
    T = perturbation(2.0, -1.0, np.deg2rad(30))
    q = requery_from_map(source, T, radius=20.0, voxel=0.0)
    back = q @ T[:3, :3].T + T[:3, 3]
    inside = source[np.linalg.norm(source - T[:3, 3], axis=1) <= 20.0]
    assert len(q) == len(inside)
    np.testing.assert_allclose(np.sort(back[:, 0]), np.sort(inside[:, 0]), atol=1e-4)


def test_natural_revisits_direction(drive_data):
    _, config, data = drive_data
    rev = find_revisits(data.database, config)
    assert (rev.direction == "same").sum() > 10 and (rev.direction == "reverse").sum() > 10
    dist = np.array([s.distance for s in data.database])
    lap = dist[-1] / 3.0  # two laps forwards, one backwards
    same_q = rev.queries[rev.direction == "same"]
    reverse_q = rev.queries[rev.direction == "reverse"]
    assert np.all((dist[same_q] > lap - 10) & (dist[same_q] < 2 * lap + 10))
    assert np.all(dist[reverse_q] > 2 * lap - 10)
    # Queries only match their own past beyond the exclusion distance.
    assert not rev.allowed[:, dist >= dist[rev.queries].max()].any()
    for qi, allowed in zip(rev.queries, rev.allowed, strict=True):
        assert np.all(dist[allowed] < dist[qi] - config.revisit_exclude_m)
    yaw_same = [abs(np.rad2deg(yaw_of(data.database[i].pose))) for i in same_q]
    assert len(yaw_same) == len(same_q)


def test_oracle_and_random_through_protocol_sets(drive_data):
    _, config, data = drive_data
    db_pos = np.array([s.position for s in data.database])
    rng = np.random.default_rng(1)
    for qs in data.query_sets:
        q_pos = qs.poses[:, :3, 3]
        oracle = np.linalg.norm(q_pos[:, None, :2] - db_pos[None, :, :2], axis=2)
        result = score(oracle, qs, db_pos, config)
        assert result["recall_at_1"] == 1.0 and result["recall_1pct"] == 1.0, qs.name
        assert result["queries"] == len(qs)
        rand = score(rng.random(oracle.shape), qs, db_pos, config)
        assert rand["recall_at_1"] < 0.35, qs.name


class RandomDescriptor(L2Distances):
    name, dim, identity = "random", 16, "random"

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def compute(self, points):
        return self.rng.normal(size=self.dim).astype(np.float32)

    def compute_batch(self, clouds):
        return np.stack([self.compute(c) for c in clouds])


def test_scancontext_and_random_end_to_end(drive_data):
    _, config, data = drive_data
    report = run_protocol(
        {"scancontext": ScanContextDescriptor(max_range=40.0), "random": RandomDescriptor()}, data, config
    )
    sc, rnd = report["descriptors"]["scancontext"], report["descriptors"]["random"]
    assert set(sc["sets"]) == {qs.name for qs in data.query_sets}
    for name in ("perturbed", "sweep_0", "sweep_180", "revisits_same", "revisits_reverse"):
        assert sc["sets"][name]["recall_at_1"] >= 0.9, name
        assert rnd["sets"][name]["recall_at_1"] <= 0.3, name
        assert len(sc["sets"][name]["recall"]) == 25
    assert set(sc["recall_at_1_vs_yaw"]) == {f"{y}" for y in range(0, 181, 15)}
    assert sc["encode_ms_per_submap"] > 0 and sc["search_ms_per_query"] > 0
    assert report["data"]["database_submaps"] == len(data.database)
    import json

    json.dumps(strip_private(report))


def test_cache_makes_second_prepare_read_nothing(tmp_path):
    frames = synthetic_drive(step=6.0, laps=1)
    config = ProtocolConfig(window=6.0, radius=30.0, voxel_size=1.0, sets=("perturbed",), max_queries=4)
    calls = []

    def source():
        calls.append(1)
        return frames

    a = prepare(source, config, cache_dir=tmp_path, fingerprint="synthetic-6", progress=False)
    b = prepare(source, config, cache_dir=tmp_path, fingerprint="synthetic-6", progress=False)
    assert len(calls) == 2  # database and source maps, once each
    assert len(a.database) == len(b.database)
    np.testing.assert_array_equal(a.query_sets[0].points[0], b.query_sets[0].points[0])


def test_bad_protocol_config():
    with pytest.raises(ValueError):
        ProtocolConfig(query_source="camera")
    with pytest.raises(ValueError):
        ProtocolConfig(sets=("perturbed", "nope"))
    with pytest.raises(ValueError, match="simulated drive"):
        prepare(synthetic_drive(step=10.0, laps=1), ProtocolConfig(query_source="render"), progress=False)


def test_real_kitti_perturbed_queries(kitti_root):
    """The evaluator on the real KITTI scans, queries re-cropped from the map at perturbed poses.

    Each of three sequences is shifted 10 km apart so that their places never coincide in one database.
    """
    from spherevlad_ros.io.datasets import KittiDataset

    frames = []
    for k, seq in enumerate(("00", "02", "05")):
        for f in KittiDataset(kitti_root, seq):
            pose = f.pose.copy()
            pose[0, 3] += 10000.0 * k
            frames.append((f.stamp + 1000.0 * k, f.points, pose))
    config = ProtocolConfig(
        database_spacing=3.0, perturb_translation=2.0, perturb_yaw_deg=180.0, sets=("perturbed",), seed=1
    )
    report = run_protocol([ScanContextDescriptor()], frames, config, progress=False)
    result = report["descriptors"]["scancontext"]["sets"]["perturbed"]
    assert result["queries"] == report["data"]["database_submaps"] >= 8
    assert result["recall_at_1"] >= 0.9


def test_cli_evaluate_kitti_layout(tmp_path, capsys):
    """`spherevlad evaluate` end to end on a KITTI-layout copy of the synthetic drive: report and plots."""
    import json

    from spherevlad_ros.cli import main
    from spherevlad_ros.io.scan_io import write_kitti_bin

    seq = tmp_path / "kitti" / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    lines = []
    for i, (_, points, pose) in enumerate(synthetic_drive(step=6.0, laps=1)):
        write_kitti_bin(seq / "velodyne" / f"{i:06d}.bin", points)
        lines.append(" ".join(f"{v:.9f}" for v in pose[:3].ravel()))
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")  # no calib.txt: poses are LiDAR poses
    out = tmp_path / "out"
    argv = ["evaluate", "--kitti", str(tmp_path / "kitti"), "--sequences", "07", "--descriptor", "scancontext"]
    argv += ["--window", "6", "--radius", "30", "--voxel", "1.0", "--max-queries", "6", "--sweep-yaws", "0,180"]
    argv += ["--out", str(out), "--cache", str(tmp_path / "cache")]
    assert main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    sc = report["descriptors"]["scancontext"]
    assert {"perturbed", "sweep_0", "sweep_180", "revisits_reverse"} <= set(sc["sets"])
    assert sc["sets"]["perturbed"]["recall_at_1"] >= 0.8
    assert report["source"]["kind"] == "kitti"
    assert (out / "recall_at_n.png").stat().st_size > 1000 and (out / "recall_vs_yaw.png").exists()
    assert "perturbed" in capsys.readouterr().out
    # Unknown data or descriptors are clean errors, not tracebacks.
    assert main(["evaluate", "--kitti", str(tmp_path / "nope"), "--descriptor", "scancontext"]) == 2


def test_render_source_moves_the_scans_and_frames_the_query(monkeypatch):
    """query_source "render": scans re-cast from poses moved by the perturbation, expressed in the query frame."""
    from scipy.spatial import cKDTree

    import spherevlad_ros.evaluation.protocol as protocol
    from spherevlad_ros.core.submaps import build_submaps
    from spherevlad_ros.evaluation.protocol import Renderer
    from spherevlad_ros.evaluation.synthetic import synthetic_world

    world = synthetic_world(0)
    cast_from = []

    def fake_render_scan(w, sensor, T, rng=None, **_):
        cast_from.append(np.array(T))
        local = (w - T[:3, 3]) @ T[:3, :3]
        local = local[np.linalg.norm(local, axis=1) < 40.0]
        return np.c_[local, np.zeros(len(local))].astype(np.float32)

    monkeypatch.setattr(protocol, "render_scan", fake_render_scan)
    frames = synthetic_drive(step=3.0, laps=1)[:20]
    config = ProtocolConfig(window=9.0, radius=30.0, voxel_size=0.5)
    submap = build_submaps(frames, config.submap_config())[3]
    renderer = Renderer(world, "fake", {s: T for s, _, T in frames}, scans=3)
    T_pert = perturbation(2.0, -1.0, np.deg2rad(30.0))
    query = renderer.query(submap, T_pert, config.submap_config())
    assert len(cast_from) == 3
    T_world_query = submap.pose @ T_pert
    for T in cast_from:  # every scan cast from its own pose shifted by the query's offset, yaw added
        original = next(
            P for _, _, P in frames if np.allclose(P[:2, 3] + (T_world_query - submap.pose)[:2, 3], T[:2, 3])
        )
        rel = np.linalg.inv(original) @ T
        assert np.rad2deg(np.arctan2(rel[1, 0], rel[0, 0])) == pytest.approx(30.0)
    world_pts = query @ T_world_query[:3, :3].T + T_world_query[:3, 3]
    d, _ = cKDTree(world).query(world_pts)
    assert np.median(d) < 0.5 and len(query) > 500
    assert np.linalg.norm(query, axis=1).max() <= 30.0 + 1e-3


def test_plots_including_cluster_histogram(tmp_path):
    import torch

    from spherevlad_ros.evaluation.plots import plot_all
    from spherevlad_ros.model.snr import assignment_statistics

    recall = {"recall_at_1": 0.5, "recall_1pct": 0.6, "recall": [0.5 + 0.02 * i for i in range(25)], "queries": 10}
    snr = assignment_statistics(torch.softmax(torch.randn(2, 8, 50), dim=1))
    report = {
        "descriptors": {
            "a": {"sets": {"perturbed": recall, "sweep_0": recall}, "recall_at_1_vs_yaw": {"0": 0.5, "180": 0.4}},
            "b": {"sets": {"perturbed": recall}, "_snr_report": snr},
        }
    }
    written = plot_all(report, tmp_path)
    assert {p.name for p in written} == {"recall_at_n.png", "recall_vs_yaw.png", "cluster_assignment.png"}
    assert all(p.stat().st_size > 1000 for p in written)
    assert plot_all({"descriptors": {"a": {"sets": {}}}}, tmp_path / "empty") == []


def test_revisit_queries_are_also_searched_with_their_one_sided_cuts(drive_data):
    frames, config, data = drive_data
    assert len(data.query_cuts) == 2 and all(len(cuts) == len(data.database) for cuts in data.query_cuts)
    for cuts in data.query_cuts:
        assert [c.stamp for c in cuts] == [s.stamp for s in data.database]
        assert all(len(c.scan_stamps) <= len(s.scan_stamps) for c, s in zip(cuts, data.database, strict=True))
    assert len(data.query_cuts[0][1].scan_stamps) < len(data.database[1].scan_stamps)  # a cut, not the submap

    descriptor = HistogramDescriptor()
    config = dataclasses.replace(config, shifted_queries_m=0.0)  # the cuts alone here; the shifts are tested below
    both = evaluate_descriptor(descriptor, data, config)["sets"]
    full = evaluate_descriptor(descriptor, dataclasses.replace(data, query_cuts=[]), config)["sets"]
    db = encode(descriptor, [s.points for s in data.database], 16)
    for qs in data.query_sets:
        if not qs.name.startswith("revisits"):
            assert both[qs.name] == full[qs.name]  # map-cut queries have no cuts
            continue
        d = distance_matrix(descriptor, db[qs.source], db)
        assert score(d, qs, db_positions(data), config) == full[qs.name]
        sides = [encode(descriptor, [c.points for c in cuts], 16) for cuts in data.query_cuts]
        for a in [db, *sides]:  # the nine pairs of views of query and entry
            for b in [db, *sides]:
                d = np.minimum(d, distance_matrix(descriptor, a[qs.source], b))
        assert score(d, qs, db_positions(data), config) == both[qs.name]
    off = prepare(frames, dataclasses.replace(config, one_sided_queries=False, sets=("revisits",)), progress=False)
    assert off.query_cuts == [] and off.info["revisit_one_sided_queries"] is False


def test_every_query_is_also_searched_from_its_shifted_centres(drive_data):
    from spherevlad_ros.core.matching import shifted_views

    _, config, data = drive_data
    assert config.shifted_queries_m == 2.0  # the default, as the pipeline's matching.shifted_queries_m
    descriptor = HistogramDescriptor()
    shifted = evaluate_descriptor(descriptor, data, config)["sets"]
    plain_config = dataclasses.replace(config, shifted_queries_m=0.0)
    plain = evaluate_descriptor(descriptor, data, plain_config)["sets"]
    db = encode(descriptor, [s.points for s in data.database], 16)
    sides = [encode(descriptor, [c.points for c in cuts], 16) for cuts in data.query_cuts]
    changed = 0
    for qs in data.query_sets:
        revisit = qs.reuse_database_descriptors
        clouds = [data.database[i].points for i in qs.source] if revisit else qs.points
        q = db[qs.source] if revisit else encode(descriptor, qs.points, 16)
        d = distance_matrix(descriptor, q, db)
        if revisit:
            for a in [db, *sides]:
                for b in [db, *sides]:
                    d = np.minimum(d, distance_matrix(descriptor, a[qs.source], b))
        assert score(d, qs, db_positions(data), plain_config) == plain[qs.name]
        for k in range(4):  # each centre against the entries (and, for revisits, their cuts)
            view = encode(descriptor, [shifted_views(c, 2.0)[k] for c in clouds], 16)
            for b in [db, *sides] if revisit else [db]:
                d = np.minimum(d, distance_matrix(descriptor, view, b))
        assert score(d, qs, db_positions(data), config) == shifted[qs.name]
        changed += shifted[qs.name] != plain[qs.name]
    assert changed > 0  # the shifted centres find other entries for some queries of this drive
    with pytest.raises(ConfigError, match="shifted_queries_m"):
        ProtocolConfig(shifted_queries_m=-1.0)
    for rings in (0, 1.5, True):
        with pytest.raises(ConfigError, match="shifted_rings"):
            ProtocolConfig(shifted_rings=rings)


def db_positions(data) -> np.ndarray:
    return np.array([s.position for s in data.database])
