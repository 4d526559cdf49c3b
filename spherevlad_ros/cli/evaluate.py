"""`spherevlad evaluate`: the paper's protocol for several descriptors side by side, JSON report plus plots.

Examples:
  spherevlad evaluate --sim urban --sim-sensor hdl64 --sim-seed 1000 --out eval/urban
  spherevlad evaluate --kitti ../shared/data/kitti_mini --sequences 00 01 02 --yaw 180 --translation 2
  spherevlad evaluate --bag drive.mcap --topic /points --poses /odom --descriptor scancontext
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from spherevlad_ros.core.config import BACKENDS
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.errors import SphereVladError
from spherevlad_ros.evaluation import sources
from spherevlad_ros.evaluation.plots import plot_all
from spherevlad_ros.evaluation.protocol import ProtocolConfig, prepare, run_protocol, strip_private
from spherevlad_ros.io import datasets
from spherevlad_ros.model.model_file import default_model_path
from spherevlad_ros.sim.sensors import SENSORS
from spherevlad_ros.sim.world import PRESETS

LOG = logging.getLogger("spherevlad.evaluate")


def _default_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "spherevlad_ros" / "submaps"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="Recall@N of SphereVLAD++, SphereVLAD and Scan Context on a drive (the paper's protocol)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_argument_group("data (one of)")
    src.add_argument(
        "--sim", metavar="PRESET", choices=sorted(PRESETS), help=f"simulate a drive: {', '.join(sorted(PRESETS))}"
    )
    src.add_argument(
        "--sim-sensor", default="hdl64", choices=sorted(SENSORS), help=f"{', '.join(sorted(SENSORS))} (default hdl64)"
    )
    src.add_argument("--sim-seed", type=int, default=1000, help="drive seed (default 1000, held out from training)")
    src.add_argument("--sim-length", type=float, default=500.0, help="drive length, metres (default 500)")
    src.add_argument("--sim-revisit", default="both", choices=("both", "same", "reverse", "none"))
    src.add_argument("--sim-scan-spacing", type=float, default=1.0, help="keep a sweep every N metres (default 1)")
    src.add_argument("--kitti", type=Path, metavar="ROOT", help="KITTI odometry layout")
    src.add_argument("--sequences", nargs="+", default=["00"], help="KITTI sequences (several: kept apart)")
    src.add_argument("--folder", type=Path, help="folder of .bin/.pcd scans (with --poses)")
    src.add_argument("--bag", type=Path, help="rosbag (ROS 2 MCAP/sqlite3 or ROS 1)")
    src.add_argument("--topic", default="/points", help="PointCloud2 topic of --bag")
    src.add_argument(
        "--poses", help="pose file (KITTI or TUM) for --folder/--bag, or an Odometry topic or 'kiss-icp' for --bag"
    )
    src.add_argument("--pose-format", default="auto", choices=("auto", "kitti", "tum"))

    d = p.add_argument_group("descriptors")
    d.add_argument(
        "--descriptor",
        action="append",
        choices=BACKENDS,
        help="descriptor to evaluate (repeatable; default: all, skipping models that are not installed)",
    )
    d.add_argument(
        "--model", action="append", default=[], metavar="NAME=PATH", help="model file of a SphereVLAD back end"
    )
    d.add_argument("--device", default="auto", help="auto, cpu or cuda")
    d.add_argument("--sc-max-range", type=float, default=80.0, help="Scan Context range, metres (paper: 80)")

    q = p.add_argument_group("protocol")
    q.add_argument("--success-radius", type=float, default=5.0, help="metres (default 5; the paper's Campus: 3)")
    q.add_argument("--spacing", type=float, default=5.0, help="database submap spacing, metres (default 5)")
    q.add_argument("--window", type=float, default=20.0, help="metres of trajectory per submap (default 20)")
    q.add_argument("--radius", type=float, default=50.0, help="submap radius, metres (default 50)")
    q.add_argument("--voxel", type=float, default=0.4, help="submap voxel size, metres (default 0.4)")
    q.add_argument("--translation", type=float, default=3.0, help="perturbed queries: +-metres (default 3)")
    q.add_argument("--yaw", type=float, default=30.0, help="perturbed queries: +-degrees (default 30)")
    q.add_argument("--sweep-translation", type=float, default=1.0, help="viewpoint sweep: +-metres (default 1)")
    q.add_argument("--sweep-yaws", default=",".join(map(str, range(0, 181, 15))), help="viewpoint sweep yaws, degrees")
    q.add_argument("--sets", default="perturbed,sweep,revisits,offset", help="query sets to run (and: density)")
    q.add_argument("--max-queries", type=int, default=None, help="at most N queries per perturbed/sweep set")
    q.add_argument(
        "--query-source", default="map", choices=("map", "render"), help="re-crop the map (default) or ray cast (sim)"
    )
    q.add_argument("--render-scans", type=int, default=5, help="scans re-rendered per query (--query-source render)")
    q.add_argument("--exclude-m", type=float, default=50.0, help="revisits: skip the last N metres (default 50)")
    q.add_argument("--exclude-s", type=float, default=0.0, help="revisits: skip the last N seconds (default 0)")
    q.add_argument(
        "--no-one-sided-queries",
        dest="one_sided_queries",
        action="store_false",
        help="revisits: search with the full submap only (default: also its one-sided cuts, as the node does)",
    )
    shifted = "also search every query from centres this far ahead, behind, left and right, as the node does"
    q.add_argument("--shifted-queries-m", type=float, default=2.0, help=f"{shifted} (default 2, 0: not)")
    q.add_argument(
        "--shifted-rings", type=int, default=1, help="rings of shifted centres, ring k at k times that (default 1)"
    )
    q.add_argument("--seed", type=int, default=0, help="seed of the query perturbations")

    o = p.add_argument_group("output")
    o.add_argument("--out", type=Path, default=Path("eval_out"), help="report.json and PNG plots go here")
    o.add_argument("--cache", type=Path, default=None, help=f"submap cache (default {_default_cache()})")
    o.add_argument("--no-cache", action="store_true", help="build submaps without caching them")
    o.add_argument("--no-plots", action="store_true")
    o.add_argument("--threads", type=int, default=None, help="torch threads")
    p.set_defaults(func=run)


def _source(args: argparse.Namespace) -> Any:

    chosen = [n for n in ("sim", "kitti", "folder", "bag") if getattr(args, n)]
    if len(chosen) != 1:
        raise SystemExit("spherevlad evaluate: give exactly one of --sim, --kitti, --folder, --bag")
    if args.sim:
        return sources.sim_source(
            args.sim,
            args.sim_sensor,
            args.sim_seed,
            args.sim_length,
            args.sim_revisit,
            args.sim_scan_spacing or None,
            args.render_scans,
        )
    if args.kitti:
        ds = [datasets.KittiDataset(args.kitti, s) for s in args.sequences]
        return sources.datasets_source(ds, {"kind": "kitti", "root": str(args.kitti), "sequences": args.sequences})
    if args.folder:
        if not args.poses:
            raise SystemExit("spherevlad evaluate: --folder needs --poses")
        ds = datasets.FolderDataset(args.folder, args.poses, args.pose_format)
        return sources.datasets_source([ds], {"kind": "folder", "scans": str(args.folder), "poses": args.poses})
    ds = datasets.BagDataset(args.bag, args.topic, args.poses or "kiss-icp", pose_format=args.pose_format)
    return sources.datasets_source(
        [ds], {"kind": "bag", "bag": str(args.bag), "topic": args.topic, "poses": args.poses or "kiss-icp"}
    )


def _descriptors(args: argparse.Namespace) -> dict[str, Any]:

    models: dict[str, str] = {}
    for item in args.model:
        name, sep, path = item.partition("=")
        if not sep or name not in BACKENDS[:2]:
            raise SystemExit(f"spherevlad evaluate: --model takes spherevlad++=PATH or spherevlad=PATH, got {item!r}")
        models[name] = path
    explicit = args.descriptor is not None
    wanted = list(dict.fromkeys(args.descriptor or BACKENDS))
    out: dict[str, Any] = {}
    for name in wanted:
        if name == "scancontext":
            out[name] = ScanContextDescriptor(max_range=args.sc_max_range)
            continue
        if name == "histogram":  # the floor: range x height histogram
            out[name] = HistogramDescriptor(max_range=args.radius)
            continue

        path = Path(models.get(name, default_model_path(name)))
        if not path.is_file() and not explicit and name not in models:
            LOG.warning("no %s model at %s: skipped (pass --model %s=PATH)", name, path, name)
            continue
        out[name] = SphereVladDescriptor(path, device=args.device)
    if not out:
        raise SystemExit("spherevlad evaluate: no descriptor to evaluate")
    return out


def _config(args: argparse.Namespace) -> Any:

    return ProtocolConfig(
        database_spacing=args.spacing,
        window=args.window,
        radius=args.radius,
        voxel_size=args.voxel,
        success_radius=args.success_radius,
        perturb_translation=args.translation,
        perturb_yaw_deg=args.yaw,
        sweep_yaws_deg=tuple(float(y) for y in args.sweep_yaws.split(",") if y.strip()),
        sweep_translation=args.sweep_translation,
        max_queries=args.max_queries,
        query_source=args.query_source,
        render_scans=args.render_scans,
        revisit_exclude_m=args.exclude_m,
        revisit_exclude_s=args.exclude_s,
        one_sided_queries=args.one_sided_queries,
        shifted_queries_m=args.shifted_queries_m,
        shifted_rings=args.shifted_rings,
        sets=tuple(s.strip() for s in args.sets.split(",") if s.strip()),
        seed=args.seed,
    )


def summary_table(report: dict[str, Any]) -> str:
    """Recall@1 / Recall@1% per query set and descriptor, as aligned text."""
    names = list(report["descriptors"])
    sets: list[str] = []
    for d in report["descriptors"].values():
        sets.extend(s for s in d["sets"] if s not in sets)
    width = max([len(s) for s in sets] + [10])
    lines = ["set".ljust(width) + "".join(f"  {n + ' R@1/R@1%':>24}" for n in names)]
    for s in sets:
        row = s.ljust(width)
        for n in names:
            r = report["descriptors"][n]["sets"].get(s)
            cell = (
                "-" if r is None else f"{100 * r['recall_at_1']:5.1f} / {100 * r['recall_1pct']:5.1f} ({r['queries']})"
            )
            row += f"  {cell:>24}"
        lines.append(row)
    for n in names:
        d = report["descriptors"][n]
        extra = f", SNR {d['snr']['snr']:.3g}" if "snr" in d else ""
        timing = f"encode {d['encode_ms_per_submap']:.1f} ms/submap, search {d['search_ms_per_query']:.2f} ms/query"
        lines.append(f"{n}: {timing}{extra}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    set_torch_threads(args.threads or None)
    try:
        config = _config(args)
        source = _source(args)
        descriptors = _descriptors(args)
        data = prepare(
            source.frames,
            config,
            cache_dir=None if args.no_cache else (args.cache or _default_cache()),
            fingerprint=source.fingerprint,
            renderer_factory=source.renderer_factory,
        )
        report = run_protocol(descriptors, data, config)
    except (SphereVladError, ValueError, OSError) as exc:
        print(f"spherevlad evaluate: {exc}", file=sys.stderr)
        return 2
    report["source"] = source.description
    args.out.mkdir(parents=True, exist_ok=True)
    plots = [] if args.no_plots else plot_all(report, args.out)
    clean = strip_private(report)
    clean["plots"] = [p.name for p in plots]
    (args.out / "report.json").write_text(json.dumps(clean, indent=2, default=float))
    print(summary_table(clean))
    print(f"report: {args.out / 'report.json'}" + (f"; plots: {', '.join(p.name for p in plots)}" if plots else ""))
    return 0
