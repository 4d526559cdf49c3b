"""Loop-closure gates on repetitive streets: precision, recall, pose-graph ATE and latency, before and after.

Simulates drives (held-out seeds) through a town of long straight streets lined with identical buildings
(`corridor`: one facade repeated, the failure of issue 18, defined here from the `urban` preset), the simulator's
`highway` preset (long straight roads, noise walls of repeated panels, guard rails) and, for reference, the `urban`
town, then runs the pipeline over each drive with two configurations:

- `today`: the gates before issue 18 (fitness / rmse only, every verified closure published at once, a Huber
  pose graph);
- `gated`: the shipped defaults (degeneracy and slide tests, pairwise consistency, a GNC pose graph).

Prints one row per drive and configuration (closures, true / false, precision, recall, ATE of odometry and of the
pose graph with and without a robust kernel, closure latency), then the per-configuration totals, and the
distribution of the degeneracy figures of true and false closures (from a run with the gates measuring only).

    .venv/bin/python bench/closures.py [--presets corridor,urban] [--seeds 12,13,14] [--length 700] [--sensor vlp16]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.types import Scan
from spherevlad_ros.core.worker import ThreadedPipeline
from spherevlad_ros.evaluation.closures import GroundTruth, evaluate_closures, pose_graph_ate
from spherevlad_ros.sim import world as sim_world
from spherevlad_ros.sim.simulation import simulate_drive

CONFIGS = {
    "today": {
        "verification.min_constraint": 0.0,
        "verification.max_ambiguity": 0.0,
        "consistency.mode": "off",
    },
    "gated": {},
}
MEASURE_ONLY = CONFIGS["today"]


def register_corridor() -> None:
    """A town of long straight streets between rows of one repeated building (no gaps, one height, few trees)."""
    if "corridor" in sim_world.PRESETS:
        return
    sim_world.PRESETS["corridor"] = dataclasses.replace(
        sim_world.PRESETS["urban"],
        name="corridor",
        block=(240.0, 320.0),
        node_jitter=0.0,
        curve_prob=0.0,
        edge_removal=0.0,
        open_fraction=0.0,
        frontage=(16.0, 16.0),
        depth=(14.0, 14.0),
        height=(14.0, 14.0),
        setback=(0.5, 0.5),
        gap=(0.0, 0.0),
        gable_prob=0.0,
        relief_prob=1.0,
        wing_prob=0.0,
        street_tree_prob=0.1,
        parked_car_prob=0.25,
        hedge_prob=0.0,
        fence_prob=0.0,
        wall_prob=0.0,
        park_tree_density=0.0,
        terrain_amplitude=0.2,
        clutter_spacing=40.0,
    )


def run_drive(drive, overrides: dict, backend: str, dump: bool = False) -> dict:
    """The pipeline over one simulated drive; closures evaluated against its ground truth."""
    config = PipelineConfig.from_dict({"descriptor.backend": backend, **overrides})
    config.worker.block_when_full = True
    pose_stamps: dict[int, float] = {}
    distances: dict[int, float] = {}

    def remember(submap) -> None:
        distances[int(submap.id)] = float(submap.distance)
        pose_stamps[int(submap.id)] = float(getattr(submap, "pose_stamp", None) or submap.stamp)

    pipeline = ThreadedPipeline(PlaceRecognitionPipeline(config, on_submap=remember))
    try:
        for f in drive.frames:
            pipeline.process_scan(Scan(f.stamp, f.points[:, :3], f.times))
        pipeline.flush()
        pipeline.wait_idle(None)
        candidates = pipeline.candidates()
        submaps = [(i, pose_stamps.get(i, s), P, distances.get(i, np.nan)) for i, s, P in pipeline.submap_poses()]
        stats = pipeline.stats()
        stamp_of = {i: s for i, s, _ in pipeline.submap_poses()}
        waits = [stamp_of[b] - stamp_of[a] for a, b in pipeline.pipeline._consistency.waits]
        clouds = (
            {int(i): pipeline.pipeline.db.entry(k).cloud for k, i in enumerate(pipeline.pipeline.db.ids)}
            if dump
            else {}
        )
    finally:
        pipeline.close()
    truth = GroundTruth(drive.stamps, drive.poses)
    evaluation = evaluate_closures(candidates, submaps, truth, config, radius=8.0)
    ate = pose_graph_ate(candidates, submaps, truth.at(np.array([s[1] for s in submaps])))
    latency = [c.latency_ms for c in candidates]
    return {
        "candidates": candidates,
        "evaluation": evaluation,
        "ate": ate,
        "latency_ms_median": float(np.median(latency)) if latency else float("nan"),
        "latency_ms_p90": float(np.percentile(latency, 90)) if latency else float("nan"),
        "consistency_rejected": int(stats.get("warnings.consistency_rejected", 0)),
        "clouds": clouds,
        "wait_s": waits,
    }


def row(name: str, config: str, r: dict) -> str:
    ev, ate = r["evaluation"], r["ate"]
    return (
        f"| {name} | {config} | {ev['closures']} | "
        f"{ev['true_positives']} / {ev['false_positives']} / {ev['unevaluated']} | "
        f"{ev['precision']:.3f} | {ev['recall']:.3f} ({ev['positives']}) | {ate['ate_before_m']:.2f} | "
        f"{ate['ate_after_m']:.2f} | {ate.get('ate_after_huber_m', float('nan')):.2f} | "
        f"{ate.get('ate_after_plain_m', float('nan')):.2f} | "
        f"{r['latency_ms_median']:.0f} / {r['latency_ms_p90']:.0f} | "
        f"{np.mean(r['wait_s']) if r['wait_s'] else 0.0:.2f} / {max(r['wait_s'], default=0.0):.2f} |"
    )


def time_gates(dump: Path, limit: int = 30) -> None:
    """Median cost of verification and of its degeneracy analysis alone, on the closures of pickled runs."""
    import pickle

    from scipy.spatial import cKDTree

    from spherevlad_ros.core.degeneracy import analyse_alignment
    from spherevlad_ros.core.verification import structure_mask, verify

    config = PipelineConfig().verification
    total, analysis = [], []
    for path in sorted(dump.glob("*.pkl")):
        with open(path, "rb") as f:
            run = pickle.load(f)
        for c in run["candidates"][:limit]:
            query = run["clouds"][c.query_id].astype(np.float64)
            match = run["clouds"][c.match_id].astype(np.float64)
            t0 = time.perf_counter()
            verify(query, match, [c.yaw], config)
            total.append(time.perf_counter() - t0)
            src = query[np.random.default_rng(0).choice(len(query), min(len(query), config.max_points), replace=False)]
            t0 = time.perf_counter()
            analyse_alignment(
                src, match, cKDTree(match), c.relative_pose, structure_mask(src, config.ground_clearance), 1.0, query
            )
            analysis.append(time.perf_counter() - t0)
    print(
        f"verification of {len(total)} published closures: median {1e3 * np.median(total):.0f} ms, of which the "
        f"degeneracy analysis and slide test {1e3 * np.median(analysis):.0f} ms "
        f"(p90 {1e3 * np.percentile(analysis, 90):.0f})"
    )


def breakdown(dump: Path) -> None:
    """The false closures of pickled runs: how far apart the places were, and how wrong the relative pose."""
    import pickle

    for path in sorted(dump.glob("*.pkl")):
        with open(path, "rb") as f:
            run = pickle.load(f)
        marks = [m for m in run["evaluation"]["per_candidate"] if m is not None]
        false = [m for m in marks if not m["correct"]]
        far = sum(m["gt_distance"] > 20.0 for m in false)
        within10 = sum(m["gt_distance"] <= 10.0 for m in marks)
        listed = ", ".join(f"{m['gt_distance']:.0f} m apart / pose off {m['translation_error_m']:.1f} m" for m in false)
        print(
            f"{path.stem}: {len(marks)} closures, {len(false)} false at 8 m ({listed}); {far} look-alikes more than "
            f"20 m apart; precision at 10 m {within10 / max(1, len(marks)):.3f}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", default="corridor,urban")
    parser.add_argument(
        "--seeds", default="12,13,14", help="held-out seeds (the gates were tuned on corridor seeds 10 and 11)"
    )
    parser.add_argument("--length", type=float, default=700.0)
    parser.add_argument("--sensor", default="vlp16")
    parser.add_argument("--backend", default="spherevlad++")
    parser.add_argument("--configs", default="today,gated")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--dump", type=Path, default=None, help="pickle each run's closures and clouds here")
    parser.add_argument(
        "--timing",
        type=Path,
        default=None,
        help="only time the gates on the runs pickled here, and list their false closures",
    )
    args = parser.parse_args()
    if args.timing is not None:
        time_gates(args.timing)
        breakdown(args.timing)
        return 0
    register_corridor()
    header = (
        "| drive | config | closures | true / false / no ground truth | precision | recall (revisited) | "
        "ATE odometry | "
        "ATE graph (GNC) | Huber | no kernel | latency ms median / p90 | consistency wait s mean / max |\n"
        + "|---" * 12
        + "|"
    )
    lines, totals, figures, out = [header], {}, {"true": [], "false": []}, []
    for preset in args.presets.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            t0 = time.perf_counter()
            drive = simulate_drive(preset, args.sensor, seed=seed, length=args.length, revisit="both")
            name = f"{preset} seed {seed}"
            print(f"{name}: {len(drive.frames)} scans simulated in {time.perf_counter() - t0:.0f} s", flush=True)
            for config in args.configs.split(","):
                t0 = time.perf_counter()
                r = run_drive(drive, CONFIGS[config], args.backend, dump=args.dump is not None)
                if args.dump is not None:
                    import pickle

                    args.dump.mkdir(parents=True, exist_ok=True)
                    keep = {k: v for k, v in r.items() if k != "ate"}
                    with open(args.dump / f"{preset}_{seed}_{config}.pkl", "wb") as f:
                        pickle.dump(keep, f)
                lines.append(row(name, config, r))
                print(lines[-1], f"({time.perf_counter() - t0:.0f} s)", flush=True)
                tot = totals.setdefault(config, {"tp": 0, "fp": 0, "found": 0.0, "pos": 0, "worse": 0})
                ev = r["evaluation"]
                tot["tp"] += ev["true_positives"]
                tot["fp"] += ev["false_positives"]
                tot["found"] += ev["recall"] * ev["positives"] if ev["positives"] else 0.0
                tot["pos"] += ev["positives"]
                tot["worse"] += int(r["ate"]["ate_after_m"] > r["ate"]["ate_before_m"] + 1e-3)
                if config == "today":
                    for c, mark in zip(r["candidates"], ev["per_candidate"], strict=True):
                        if mark is not None:
                            kind = "true" if mark["correct"] else "false"
                            figures[kind].append((c.fitness, c.constraint, c.ambiguity, mark["gt_distance"], name))
                out.append(
                    {
                        "drive": name,
                        "config": config,
                        **{
                            k: v
                            for k, v in r["evaluation"].items()
                            if k
                            in ("closures", "true_positives", "false_positives", "precision", "recall", "positives")
                        },
                        "ate": {k: v for k, v in r["ate"].items() if k != "optimised"},
                        "latency_ms_median": r["latency_ms_median"],
                        "latency_ms_p90": r["latency_ms_p90"],
                    }
                )
    print("\n".join(lines))
    for config, t in totals.items():
        precision = t["tp"] / max(1, t["tp"] + t["fp"])
        print(
            f"{config}: precision {precision:.3f} ({t['tp']} / {t['tp'] + t['fp']}), recall "
            f"{t['found'] / max(1, t['pos']):.3f} of {t['pos']} revisited submaps, pose graph worse than odometry "
            f"on {t['worse']} drives"
        )
    for kind, values in figures.items():
        if values:
            v = np.array([x[:4] for x in values], dtype=np.float64)
            print(
                f"{kind} closures ({len(v)}), gates measuring only: fitness {np.nanpercentile(v[:, 0], [5, 50, 95])}, "
                f"constraint {np.nanpercentile(v[:, 1], [5, 50, 95])}, "
                f"ambiguity {np.nanpercentile(v[:, 2], [5, 50, 95])}"
            )
    for kind in ("false",):
        for x in figures[kind]:
            print(f"  false: fitness {x[0]:.2f} constraint {x[1]:.3f} ambiguity {x[2]:.2f} apart {x[3]:.0f} m ({x[4]})")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
