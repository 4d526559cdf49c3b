"""Soak benchmark (not run in tests): place_node fed a simulated drive at real time for --minutes, memory over time.

The drive (one lap of --length metres through a procedural town, revisiting itself) is rendered once and then
replayed lap after lap (alternately forwards and backwards, so the trajectory never jumps) with increasing stamps,
best effort like a LiDAR driver, to an in-process place_node that
runs the real pipeline. Every --sample seconds it prints resident memory, database size, clouds in / processed /
dropped, stamp gaps, loop closures and warnings; at the end the memory growth split into the database's share
and the rest (which should be flat).

    .venv/bin/python bench/soak.py --minutes 30
    .venv/bin/python bench/soak.py --minutes 5 --sensor hdl64 --backend scancontext --csv /tmp/soak.csv
"""

from __future__ import annotations

import argparse
import csv
import os
import random
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0, help="how long to run (default 30)")
    p.add_argument("--sensor", default="vlp16", help="vlp16 | hdl64 | os1_64 | os1_128 (default vlp16)")
    p.add_argument("--backend", default="spherevlad++", help="descriptor back end (default spherevlad++)")
    p.add_argument("--length", type=float, default=400.0, help="metres of one lap of the drive (default 400)")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed, 1 = real time")
    p.add_argument("--sample", type=float, default=10.0, help="seconds between samples (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--csv", type=Path, default=None, help="also write the samples here")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a node parameter (repeatable)")
    return p.parse_args()


def main() -> int:
    args = _parse()
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from spherevlad_ros.io.pointcloud import make_cloud
    from spherevlad_ros.node.place_node import PlaceNode
    from spherevlad_ros.sim.simulation import simulate_drive

    t = time.perf_counter()
    drive = simulate_drive("urban", args.sensor, seed=args.seed, length=args.length, revisit="both")
    frames = drive.frames
    period = float(np.median(np.diff(drive.stamps)))
    lap = len(frames) * period
    print(
        f"drive: {len(frames)} {args.sensor} clouds ({np.mean([len(f.points) for f in frames]):.0f} points), "
        f"{drive.metadata['length_driven_m']:.0f} m, {lap:.1f} s a lap, rendered in {time.perf_counter() - t:.0f} s",
        flush=True,
    )

    rclpy.init()
    overrides = [Parameter("descriptor.backend", value=args.backend)]
    for item in args.set:
        key, _, value = item.partition("=")
        overrides.append(Parameter(key.strip(), value=yaml.safe_load(value)))
    node = PlaceNode(parameter_overrides=overrides)
    print(f"thread switch interval {sys.getswitchinterval() * 1e3:g} ms", flush=True)
    player = rclpy.create_node("soak_player")
    pub = player.create_publisher(PointCloud2, "points", qos_profile_sensor_data)
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    executor.add_node(player)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()

    stop = threading.Event()
    published = [0]

    # Laps alternate forward and backward, so the trajectory is continuous (no jump back to the start).
    n = len(frames)
    order = list(range(n)) + list(range(n - 1, -1, -1))

    def play() -> None:
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            frame = frames[order[k % len(order)]]
            stamp = 1.0e9 + k * period
            due = start + (stamp - 1.0e9) / args.rate
            delay = due - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            msg = make_cloud(frame.points[:, :3], intensity=frame.points[:, 3], times=frame.times, stamp=stamp)
            pub.publish(msg)
            published[0] += 1
            k += 1

    proc = psutil.Process()
    rows: list[dict] = []
    player_thread = threading.Thread(target=play, daemon=True)
    player_thread.start()
    t0 = time.monotonic()
    end = t0 + args.minutes * 60.0
    header = (
        "t_s  rss_mb  db_size  published  messages_in  processed  intake_dropped  stamp_gaps  loops  process_ms  "
        "encode_ms_mean  warnings"
    )
    print(header, flush=True)
    try:
        while time.monotonic() < end:
            time.sleep(min(args.sample, max(0.0, end - time.monotonic())))
            s = node.stats()
            warnings = {k[len("warnings.") :]: v for k, v in s.items() if k.startswith("warnings.")}
            row = {
                "t_s": round(time.monotonic() - t0, 1),
                "rss_mb": round(proc.memory_info().rss / 2**20, 1),
                "db_size": s.get("database_size", 0),
                "published": published[0],
                "messages_in": s["messages_in"],
                "processed": s["scans_processed"],
                "intake_dropped": s["intake_dropped"],
                "stamp_gaps": s["stamp_gaps"],
                "loops": s["candidates_published"],
                "process_ms": round(s["process_ms_last"], 1),
                "encode_ms_mean": s.get("encode_ms_mean", 0.0),
                "warnings": ";".join(f"{k}={v}" for k, v in sorted(warnings.items())),
            }
            rows.append(row)
            print("  ".join(str(v) for v in row.values()), flush=True)
    except KeyboardInterrupt:
        print("interrupted: summary of the samples so far", flush=True)
    finally:
        stop.set()
        player_thread.join(timeout=10.0)  # no publish may be in flight when the player node goes
        node.close()
        executor.shutdown()
        spin.join(timeout=10.0)
        node.destroy_node()
        player.destroy_node()
        rclpy.try_shutdown()

    if args.csv:
        with args.csv.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if len(rows) >= 2:
        first, last = rows[0], rows[-1]
        growth = last["rss_mb"] - first["rss_mb"]
        db_growth = last["db_size"] - first["db_size"]
        # A fit of RSS against database size separates the database's memory from any other growth.
        rss = np.array([r["rss_mb"] for r in rows])
        db = np.array([r["db_size"] for r in rows], dtype=float)
        per_entry = float(np.polyfit(db, rss, 1)[0]) if np.ptp(db) > 0 else 0.0
        print(
            f"summary: {args.minutes:g} min, {last['published']} clouds published, {last['processed']} processed, "
            f"{last['intake_dropped']} dropped in the node, {last['stamp_gaps']} stamp gaps, {last['loops']} loop "
            f"closures; RSS {first['rss_mb']:.0f} -> {last['rss_mb']:.0f} MB ({growth:+.0f} MB) while the database "
            f"grew by {db_growth} submaps (~{per_entry * 1024:.0f} KB per submap by fit; the rest "
            f"{growth - per_entry * db_growth:+.0f} MB); warnings: {last['warnings'] or 'none'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
