"""`spherevlad simulate`: a simulated LiDAR drive through a procedural town, as KITTI layout and/or rosbag2.

Examples:
  spherevlad simulate --preset urban --sensor hdl64 --seed 0 --length 500 --out sim/urban0
  spherevlad simulate --preset campus --sensor os1_64 --length 300 --format mcap,sqlite3 --out sim/campus

Output under --out: sequences/00/ (KITTI odometry layout, see spherevlad_ros/sim/writers.py), bag_mcap/ and
bag_sqlite3/ (rosbag2 folders with /points and /ground_truth/odom).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

FORMATS = ("kitti", "mcap", "sqlite3")


def register(subparsers: Any) -> None:
    from spherevlad_ros.sim.sensors import SENSORS
    from spherevlad_ros.sim.world import PRESETS

    p = subparsers.add_parser(
        "simulate",
        help="simulate a LiDAR drive through a procedural town (KITTI layout and rosbag2)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="urban", choices=sorted(PRESETS), help="kind of town (default urban)")
    p.add_argument("--sensor", default="hdl64", choices=sorted(SENSORS), help="LiDAR model (default hdl64)")
    p.add_argument("--seed", type=int, default=0, help="seed of the town and the drive (default 0)")
    p.add_argument("--length", type=float, default=500.0, help="drive length, metres (default 500)")
    p.add_argument("--revisit", default="both", choices=("both", "same", "reverse", "none"))
    p.add_argument("--frame-rate", type=float, default=None, help="sweeps per second (default: the sensor's, 10)")
    p.add_argument("--scan-spacing", type=float, default=None, help="keep only sweeps at least N metres apart")
    p.add_argument("--world-size", type=float, default=None, help="town size, metres (default: from --length)")
    p.add_argument("--motion-distortion", action="store_true", help="move the sensor during each sweep")
    p.add_argument("--format", default="kitti,mcap", help="comma-separated subset of kitti,mcap,sqlite3")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from spherevlad_ros.sim import simulate_drive, write_kitti, write_rosbag

    formats = [f.strip() for f in str(args.format).split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        print(
            f"spherevlad simulate: --format must be a subset of {','.join(FORMATS)}, got {args.format!r}",
            file=sys.stderr,
        )
        return 2
    bags = [args.out / f"bag_{f}" for f in formats if f != "kitti"]
    taken = [b for b in bags if b.exists()]
    if taken:
        print(f"spherevlad simulate: {taken[0]} exists (rosbag2 writes a new folder)", file=sys.stderr)
        return 2
    bar = tqdm(total=None, unit="scan", desc="simulating", disable=args.no_progress, file=sys.stderr)

    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    try:
        drive = simulate_drive(
            preset=args.preset,
            sensor=args.sensor,
            seed=args.seed,
            length=args.length,
            revisit=args.revisit,
            frame_rate=args.frame_rate,
            scan_spacing=args.scan_spacing,
            motion_distortion=args.motion_distortion,
            world_size=args.world_size,
            progress=progress,
        )
    except ValueError as exc:
        bar.close()
        print(f"spherevlad simulate: {exc}", file=sys.stderr)
        return 2
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    if "kitti" in formats:
        written.append(str(write_kitti(drive, args.out / "sequences" / "00")))
    for fmt in formats:
        if fmt != "kitti":
            written.append(str(write_rosbag(drive, args.out / f"bag_{fmt}", storage=fmt)))
    summary = {k: drive.metadata[k] for k in ("preset", "sensor", "seed", "frames", "length_driven_m")}
    summary["revisit_pairs"] = len(drive.revisits())
    summary["written"] = written
    print(json.dumps(summary, indent=1))
    return 0
