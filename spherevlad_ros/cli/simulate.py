"""`spherevlad simulate`: a simulated LiDAR drive through a procedural town, as rosbag2 and/or KITTI layout.

Examples:
  spherevlad simulate --preset urban --sensor hdl64 --seed 0 --length 500 --out sim/urban0
  spherevlad simulate --preset highway --sensor os1_64 --length 300 --format kitti,mcap,sqlite3 --out sim/hw

Output under --out: bag_mcap/ (default) and bag_sqlite3/ (rosbag2 folders with /points, /ground_truth/odom and
/imu), sequences/00/ (KITTI odometry layout, see spherevlad_ros/sim/writers.py). The estimated size is printed
before anything is simulated; frames are written as they are rendered, so memory does not grow with --length.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

FORMATS = ("kitti", "mcap", "sqlite3")
# Bytes per point: KITTI .bin 16 + times 4; bag cloud 22 (x, y, z, intensity, ring, time).
_BYTES_PER_POINT = {"kitti": 20, "mcap": 22, "sqlite3": 22}


def register(subparsers: Any) -> None:
    from spherevlad_ros.sim.sensors import SENSORS
    from spherevlad_ros.sim.simulation import DEFAULT_START_STAMP, MAX_LENGTH_M
    from spherevlad_ros.sim.world import PRESETS

    p = subparsers.add_parser(
        "simulate",
        help="simulate a LiDAR drive through a procedural town (rosbag2 and/or KITTI layout)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="urban", choices=sorted(PRESETS), help="kind of town (default urban)")
    p.add_argument("--sensor", default="hdl64", choices=sorted(SENSORS), help="LiDAR model (default hdl64)")
    p.add_argument("--seed", type=int, default=0, help="seed of the town and the drive (default 0)")
    p.add_argument(
        "--length", type=float, default=500.0, help=f"drive length, metres (default 500, at most {MAX_LENGTH_M:.0f})"
    )
    p.add_argument("--revisit", default="both", choices=("both", "same", "reverse", "none"))
    p.add_argument("--frame-rate", type=float, default=None, help="sweeps per second (default: the sensor's, 10)")
    p.add_argument("--scan-spacing", type=float, default=None, help="keep only sweeps at least N metres apart")
    p.add_argument("--world-size", type=float, default=None, help="town size, metres (default: from --length)")
    p.add_argument("--no-motion-distortion", action="store_true", help="a static sensor during each sweep")
    p.add_argument("--motion-distortion", action="store_true", help=argparse.SUPPRESS)  # the default now
    p.add_argument("--static-world", action="store_true", help="nothing changes between visits, nothing moves")
    p.add_argument("--no-ego", action="store_true", help="the carrying vehicle hides nothing")
    p.add_argument(
        "--start-stamp",
        type=float,
        default=DEFAULT_START_STAMP,
        help=f"stamp of the first sweep, seconds since 1970 (default {DEFAULT_START_STAMP:.0f}, 2024-06-01 12:00 UTC)",
    )
    p.add_argument("--format", default="mcap", help="comma-separated subset of kitti,mcap,sqlite3 (default mcap)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"spherevlad simulate: {msg}", file=sys.stderr)
    return 2


def _check_writable(out: Path) -> str | None:
    """None if out can be created and written to, else why not."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"--out {out} is not writable: {exc.strerror or exc}"
    return None


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from spherevlad_ros.sim import simulate_drive
    from spherevlad_ros.sim.writers import write_drive

    formats = [f.strip() for f in str(args.format).split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        return _fail(f"--format must be a subset of {','.join(FORMATS)}, got {args.format!r}")
    bags = {f: args.out / f"bag_{f}" for f in formats if f != "kitti"}
    taken = [b for b in bags.values() if b.exists()]
    if taken:
        return _fail(f"{taken[0]} exists (rosbag2 writes a new folder)")
    try:
        drive = simulate_drive(
            preset=args.preset,
            sensor=args.sensor,
            seed=args.seed,
            length=args.length,
            revisit=args.revisit,
            frame_rate=args.frame_rate,
            scan_spacing=args.scan_spacing,
            motion_distortion=not args.no_motion_distortion,
            world_size=args.world_size,
            start_stamp=args.start_stamp,
            changes=not args.static_world,
            ego_occlusion=not args.no_ego,
        )
    except ValueError as exc:
        return _fail(str(exc))
    problem = _check_writable(args.out)
    if problem:
        return _fail(problem)
    # Size up front: rays x the share that return (about 0.85 in these towns) x bytes per point.
    points = drive.sensor.beams * drive.sensor.columns * 0.85 * len(drive)
    size = sum(_BYTES_PER_POINT[f] for f in formats) * points
    print(
        f"spherevlad simulate: {len(drive)} sweeps of {drive.sensor.name}, {drive.metadata['length_driven_m']:.0f} m; "
        f"writing {','.join(formats)} to {args.out}, about {size / 1e9:.2f} GB",
        file=sys.stderr,
    )
    progress_on = not args.no_progress and sys.stderr.isatty()
    bar = tqdm(total=len(drive), unit="scan", desc="simulating", disable=not progress_on, file=sys.stderr)
    try:
        written = write_drive(
            drive,
            kitti=args.out / "sequences" / "00" if "kitti" in formats else None,
            bags=bags,
            progress=lambda done, total: bar.update(done - bar.n),
        )
    except OSError as exc:
        bar.close()
        return _fail(f"writing {args.out} failed: {exc.strerror or exc}")
    bar.close()
    summary = {k: drive.metadata[k] for k in ("preset", "sensor", "seed", "frames", "length_driven_m")}
    summary["revisit_pairs"] = len(drive.revisits())
    summary["written"] = [str(p) for p in written]
    print(json.dumps(summary, indent=1))
    return 0
