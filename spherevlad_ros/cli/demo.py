"""`spherevlad demo`: simulate a drive with same- and reverse-direction revisits, write it as a rosbag2, replay it
through the pipeline with the shipped model, and report the loop closures, their precision/recall and the ATE
before/after the pose graph, with a PNG of the trajectory. Needs nothing outside the repository; minutes."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from pathlib import Path

from spherevlad_ros.cli.replay import print_summary, progress_wanted
from spherevlad_ros.core.backend import UNTRAINED_NOTE
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.errors import SphereVladError
from spherevlad_ros.model.model_file import default_model_path
from spherevlad_ros.replay import replay
from spherevlad_ros.sim.sensors import SENSORS
from spherevlad_ros.sim.simulation import simulate_drive
from spherevlad_ros.sim.world import PRESETS
from spherevlad_ros.sim.writers import write_rosbag

DEFAULT_OUT = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "spherevlad_ros" / "demo"
"""Regenerable output (a 220 MB bag): a cache, not the working directory."""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="simulate a drive with revisits, replay it through the pipeline, report closures and ATE",
        description=__doc__,
    )
    p.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output directory, about 250 MB (default {DEFAULT_OUT})"
    )
    p.add_argument("--length", type=float, default=350.0, help="metres to drive (default 350)")
    p.add_argument("--sensor", default="vlp16", choices=sorted(SENSORS), help="simulated LiDAR (default vlp16)")
    p.add_argument("--preset", default="urban", choices=sorted(PRESETS), help="town preset (default urban)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="spherevlad++", help="spherevlad++ (default), spherevlad, scancontext")
    p.add_argument(
        "--config", type=Path, default=None, help="pipeline parameters or a node params file (config/lio_sam.yaml)"
    )
    p.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.backend not in ("scancontext", "histogram") and not default_model_path(args.backend).is_file():
        print(
            "\n"
            + "!" * 100
            + f"\n!!! NO SHIPPED MODEL {default_model_path(args.backend)}: {UNTRAINED_NOTE}.\n!!! Closures then "
            "come from geometric verification alone.\n" + "!" * 100 + "\n",
            flush=True,
        )
    t0 = time.perf_counter()
    print(
        f"simulating a {args.length:g} m {args.preset} drive ({args.sensor}, revisits: same + reverse) ...", flush=True
    )
    try:
        drive = simulate_drive(
            args.preset,
            args.sensor,
            seed=args.seed,
            length=args.length,
            revisit="both",
            motion_distortion=True,
        )
        bag = out / f"drive_{args.storage}"
        if bag.exists():
            shutil.rmtree(bag)
        write_rosbag(drive, bag, storage=args.storage, topic="/points", odom_topic="/ground_truth/odom")
        revisits = drive.revisits()
        print(
            f"  {len(drive)} scans, {drive.metadata['length_driven_m']:.0f} m, "
            f"{sum(s for *_, s in revisits)} same- and {sum(not s for *_, s in revisits)} reverse-direction revisit "
            f"scans; bag {bag} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
        overrides = {"descriptor.backend": args.backend}
        config = (
            PipelineConfig.from_file(args.config, overrides) if args.config else PipelineConfig.from_dict(overrides)
        )
        print(f"replaying through the pipeline ({args.backend}) ...", flush=True)
        result = replay(
            bag, "/points", config, poses="/ground_truth/odom", out=out, progress=progress_wanted(args.no_progress)
        )
    except (SphereVladError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print_summary(result)
    print(f"demo finished in {time.perf_counter() - t0:.0f} s")
    return 0
