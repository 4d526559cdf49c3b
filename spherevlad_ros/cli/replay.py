"""`spherevlad replay BAG --topic /points`: run the place-recognition pipeline over a rosbag."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from spherevlad_ros.core.backend import UNTRAINED_NOTE
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.errors import ConfigError, SphereVladError
from spherevlad_ros.evaluation.closures import GT_RADIUS
from spherevlad_ros.replay import ReplayResult, replay

CHECK_COUNTS = frozenset(
    {"verification_rejected", "overlap_rejected", "consistency_rejected", "odometry_implausible", "ambiguous"}
)
"""Pipeline counts of database hits that verification or consistency turned down: its work, not faults."""


def progress_wanted(no_progress: bool) -> bool:
    """Progress bars only on a terminal (a log file would get one carriage-return line per update)."""
    return not no_progress and sys.stderr.isatty()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="replay a rosbag2 (MCAP/sqlite3) or ROS 1 bag through the pipeline",
        description="Replay a bag through the pipeline; write closures (CSV/JSON), and with ground truth report "
        "loop-closure precision/recall, ATE before/after a pose graph, and a PNG of the trajectory.",
    )
    p.add_argument("bag", type=Path, nargs="?", help="bag directory (rosbag2) or .bag file (ROS 1)")
    p.add_argument("--topic", default="/points", help="sensor_msgs/PointCloud2 topic (default /points)")
    p.add_argument("--poses", default=None, help="ground truth: TUM/KITTI pose file or a nav_msgs/Odometry topic")
    p.add_argument("--database", type=Path, default=None, help="prior database directory to load first")
    p.add_argument("--localisation", action="store_true", help="match against --database without adding to it")
    p.add_argument("--out", type=Path, default=Path("replay_out"), help="output directory (default replay_out)")
    p.add_argument("--rate", type=float, default=None, help="real-time factor (default: as fast as possible)")
    p.add_argument("--config", type=Path, default=None, help="pipeline parameters (YAML/JSON, or a node params file)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override one parameter (see --help-params)"
    )
    p.add_argument("--help-params", action="store_true", help="list every pipeline parameter and exit")
    p.add_argument(
        "--gt-radius",
        type=float,
        default=GT_RADIUS,
        help=f"metres within which a closure counts as correct (default {GT_RADIUS:g})",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def params_help() -> str:
    """The pipeline parameters with their defaults, allowed values and descriptions (from the config fields)."""
    lines = []
    for spec in PipelineConfig().specs():
        allowed = f" [{spec.constraints}]" if spec.constraints else ""
        lines.append(f"{spec.name} = {spec.default!r}{allowed}\n    {spec.description}")
    return "\n".join(lines)


def load_config(path: Path | None, overrides: list[str]) -> PipelineConfig:
    """PipelineConfig from an optional YAML/JSON file (or a node params file) plus KEY=VALUE overrides."""
    data: dict = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        data[key.strip()] = value.strip()
    return PipelineConfig.from_file(path, data) if path is not None else PipelineConfig.from_dict(data)


def run(args: argparse.Namespace) -> int:
    if args.help_params:
        print(params_help())
        return 0
    if args.bag is None:
        print("error: the bag argument is required", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.rate is not None and not args.rate > 0:
        print("error: --rate must be > 0", file=sys.stderr)
        return 2
    try:
        config = load_config(args.config, args.set)
        result = replay(
            args.bag,
            args.topic,
            config,
            poses=args.poses,
            database=args.database,
            localisation_only=args.localisation,
            out=args.out,
            rate=args.rate,
            progress=progress_wanted(args.no_progress),
            gt_radius=args.gt_radius,
        )
    except (SphereVladError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print_summary(result)
    if result.corrupt:
        print(f"error: {result.corrupt}; the results above cover the {result.scans} clouds before it", file=sys.stderr)
        return 1
    return 0


def print_summary(result: ReplayResult) -> None:
    """Human-readable summary of a ReplayResult."""
    st = result.stats
    print(
        f"{result.scans} scans in {result.wall_s:.1f} s ({result.unreadable} unreadable, "
        f"{st['frames_dropped'] + st.get('rejected', 0)} rejected), {st['submaps']} submaps, "
        f"{len(result.candidates)} loop closures"
    )
    if not st.get("model_trained", 1):
        print(f"WARNING: {UNTRAINED_NOTE}")
    if result.candidates:
        print(
            f"  {'query':>5} {'match':>5}  {'t_query (s)':>16} {'t_match (s)':>16}  "
            f"{'descriptor':>10}  fitness  rmse (m)"
        )
    for c in result.candidates:
        print(
            f"  {c.query_id:5d} {c.match_id:5d}  {c.query_stamp:16.3f} {c.match_stamp:16.3f}  "
            f"{c.descriptor_distance:10.3f}  {c.fitness:7.2f}  {c.rmse:8.2f}"
        )
    if not result.evaluation and result.pose_topics:
        print(
            f"no ground truth given; the bag has pose topics {', '.join(result.pose_topics)}: "
            f"--poses {result.pose_topics[0]} reports precision, recall and ATE"
        )
    if result.evaluation:
        ev = result.evaluation
        print(
            f"precision {ev['precision']:.3f} ({ev['true_positives']}/{ev['true_positives'] + ev['false_positives']}), "
            f"recall {ev['recall']:.3f} of {ev['positives']} revisited submaps (within {ev['radius_m']:g} m)"
        )
        tol = ev["constraint_tolerance"]
        judged = ev["true_positives"] + ev["false_positives"]
        print(
            f"relative poses right (within {tol['translation_m']:g} m and {tol['yaw_deg']:g} deg of the ground truth): "
            f"{ev['constraints_ok']}/{judged}"
        )
    if result.lio_sam:
        lio = result.lio_sam
        why = ", ".join(f"{k} {v}" for k, v in lio["discarded"].items())
        print(
            f"LIO-SAM's loop input would take {lio['accepted']} of {lio['offered']} closures"
            + (f" (discarded: {why}; config/lio_sam.yaml, docs/node.md)" if why else "")
        )
    if result.ate:
        ate = result.ate
        print(f"ATE odometry {ate['ate_before_m']:.3f} m -> pose graph {ate['ate_after_m']:.3f} m", end="")
        if "ate_after_plain_m" in ate:
            print(f" (GNC; no robust kernel {ate['ate_after_plain_m']:.3f} m, Huber {ate['ate_after_huber_m']:.3f} m)")
        else:
            print()
    counts = {k[9:]: v for k, v in st.items() if k.startswith("warnings.")}
    checks = {k: v for k, v in counts.items() if k in CHECK_COUNTS}
    problems = {k: v for k, v in counts.items() if k not in CHECK_COUNTS}
    if checks:
        print("candidates the checks turned down (normal): " + ", ".join(f"{k} {v}" for k, v in checks.items()))
    if problems:
        print("bad input or losses: " + ", ".join(f"{k} {v}" for k, v in problems.items()))
    for f in result.files:
        print(f"wrote {f}")
