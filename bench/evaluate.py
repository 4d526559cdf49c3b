"""Evaluation time per 1000 queries for each descriptor: encoding the query submaps plus searching a database.

Queries are perturbed re-crops (the paper's protocol) of the submaps of the synthetic drive
(spherevlad_ros.evaluation.synthetic, about 6k points a submap after 0.4 m voxels) or, with --kitti, of the
real KITTI scans. The database is the drive's submap descriptors, tiled with small noise to --db-size rows, so
search time is measured at a realistic size. Scan Context is timed twice: the exact column-shift
distance to every row (what the evaluator ranks with) and the paper's ring-key k-d tree pre-search of 10
candidates (what a live system would use). SphereVLAD back ends use the shipped model files, or untrained
ones of the same architecture when none is installed (the speed is the same).

    .venv/bin/python bench/evaluate.py [--queries 40] [--db-size 1000] [--threads 2] [--kitti ../shared/data/kitti_mini]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.evaluation.protocol import ProtocolConfig, distance_matrix, encode, prepare
from spherevlad_ros.evaluation.synthetic import synthetic_drive


def descriptors(names: list[str], tmp: Path) -> dict:
    from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
    from spherevlad_ros.model.model_file import default_model_path, export_untrained_model

    out = {}
    for name in names:
        if name == "scancontext":
            out[name] = ScanContextDescriptor()
            continue
        path = default_model_path(name)
        label = name
        if not path.is_file():
            path = tmp / f"{name}.pt"
            export_untrained_model(path, name)
            label = f"{name} (untrained weights)"
        out[label] = SphereVladDescriptor(path, device="cpu")
    return out


def frames_for(args: argparse.Namespace):
    if args.kitti is None:
        return synthetic_drive(step=1.5)
    from spherevlad_ros.evaluation.sources import _separated
    from spherevlad_ros.io.datasets import KittiDataset

    return list(_separated([KittiDataset(args.kitti, s) for s in ("00", "01", "02", "03", "04", "05")]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--queries", type=int, default=40, help="queries timed per descriptor (scaled to 1000)")
    p.add_argument("--db-size", type=int, default=1000)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--kitti", type=Path, default=None, help="use the real KITTI scans instead of the synthetic drive")
    p.add_argument("--descriptors", default="spherevlad++,spherevlad,scancontext")
    args = p.parse_args()
    set_torch_threads(args.threads)

    config = ProtocolConfig(max_queries=args.queries, sets=("perturbed",), database_spacing=2.0 if args.kitti else 5.0)
    t = time.perf_counter()
    data = prepare(frames_for(args), config, progress=False)
    queries = data.query_sets[0].points
    print(
        f"data: {'KITTI mini' if args.kitti else 'synthetic drive'}, {len(data.database)} submaps, "
        f"{np.mean([len(q) for q in queries]):.0f} points/query, prepared in {time.perf_counter() - t:.1f} s; "
        f"torch threads {args.threads}, database {args.db_size} rows"
    )
    rng = np.random.default_rng(0)
    print(f"{'descriptor':34s} {'encode ms/q':>12s} {'search ms/q':>12s} {'s per 1000 queries':>20s}")
    with tempfile.TemporaryDirectory() as tmp:
        for label, desc in descriptors(args.descriptors.split(","), Path(tmp)).items():
            encode(desc, queries[:2], 2)  # warm-up (TorchScript profiling runs, BLAS start)
            db = encode(desc, [s.points for s in data.database], 16)
            reps = int(np.ceil(args.db_size / len(db)))
            db = np.tile(db, (reps, 1))[: args.db_size]
            db = (db + rng.normal(0, 1e-3, db.shape) * (db != 0)).astype(np.float32)
            t = time.perf_counter()
            q = encode(desc, queries, 16)
            encode_ms = 1000 * (time.perf_counter() - t) / len(queries)
            t = time.perf_counter()
            distance_matrix(desc, q, db)
            search_ms = 1000 * (time.perf_counter() - t) / len(queries)
            print(f"{label:34s} {encode_ms:12.1f} {search_ms:12.2f} {(encode_ms + search_ms):20.1f}")
            if isinstance(desc, ScanContextDescriptor):
                tree = desc.build_tree(db)
                t = time.perf_counter()
                for row in q:
                    desc.search(row, db, k=1, tree=tree)
                search_ms = 1000 * (time.perf_counter() - t) / len(queries)
                label = f"{label} (ring-key top-{desc.candidates})"
                print(f"{label:34s} {encode_ms:12.1f} {search_ms:12.2f} {(encode_ms + search_ms):20.1f}")


if __name__ == "__main__":
    main()
