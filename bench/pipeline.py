"""Pipeline benchmark: real-time replay of a simulated 10 Hz HDL-64 drive, and database search at scale.

Prints: scans dropped (a keep-last-1 subscription, like the node's sensor-data QoS: a scan arriving while the
callback is busy replaces the waiting one), per-scan callback time median/p99 (wall clock and the callback
thread's CPU time), submap-completion-to-candidate latency, encode time, the process's CPU time per scan,
database search time at 10k and 1M entries (exact numpy, faiss flat, faiss IVF) and resident memory. CPU times
compare runs on a machine that other work shares; wall-clock figures there include waiting for a core.

    .venv/bin/python bench/pipeline.py [--seconds 30] [--sensor hdl64] [--db-sizes 10000,1000000] [--backend ...]

The pipeline runs with the sensor's profile, config/<sensor>.yaml (as a robot with that sensor would), unless
--params names another file (or "none" for the built-in defaults).
"""

from __future__ import annotations

import argparse
import gc
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.database import DatabaseEntry, DescriptorDatabase
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.runner import apply_switch_interval
from spherevlad_ros.core.types import Scan
from spherevlad_ros.core.worker import ThreadedPipeline


def rss_mb() -> float:
    """Current resident set size, MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def realtime_replay(frames: list, config: PipelineConfig, rate: float = 1.0) -> dict:
    """Publish frames at their stamps (scaled by `rate`) into a keep-last-1 slot; one callback thread consumes."""
    slot: list = []
    cv = threading.Condition()
    done = threading.Event()
    dropped = 0
    callback_ms: list[float] = []
    callback_cpu_ms: list[float] = []
    apply_switch_interval(config.worker)  # what the node's ScanRunner does
    pipeline = ThreadedPipeline(PlaceRecognitionPipeline(config))

    def callback_loop() -> None:
        while True:
            with cv:
                while not slot and not done.is_set():
                    cv.wait()
                if not slot:
                    return
                frame = slot.pop()
            t, c = time.perf_counter(), time.thread_time()
            pipeline.process_scan(Scan(frame.stamp, frame.points[:, :3], frame.times))
            callback_ms.append((time.perf_counter() - t) * 1000.0)
            callback_cpu_ms.append((time.thread_time() - c) * 1000.0)

    worker = threading.Thread(target=callback_loop, name="callback")
    cpu_start = time.process_time()
    worker.start()
    start = time.perf_counter()
    t0 = frames[0].stamp
    rss_series = []
    for k, frame in enumerate(frames):
        delay = (frame.stamp - t0) / rate - (time.perf_counter() - start)
        if delay > 0:
            time.sleep(delay)
        with cv:
            if slot:
                slot.clear()
                dropped += 1
            slot.append(frame)
            cv.notify()
        if k % 50 == 0:
            rss_series.append(round(rss_mb()))
    with cv:
        done.set()
        cv.notify()
    worker.join()
    pipeline.flush()
    pipeline.wait_idle(60)
    cpu_s = time.process_time() - cpu_start
    stats = pipeline.stats()
    latencies = [c.latency_ms for c in pipeline.candidates()]
    pipeline.close()
    return {
        "scans": len(frames),
        "dropped": dropped,
        "processed": len(callback_ms),
        "callback_ms": callback_ms,
        "callback_cpu_ms": callback_cpu_ms,
        "cpu_s": cpu_s,
        "latency_ms": latencies,
        "stats": stats,
        "rss_series": rss_series,
        "model_trained": pipeline.trained,
    }


def offline_replay(frames: list, config: PipelineConfig) -> dict:
    """As fast as possible, nothing dropped: the cost of each stage without the real-time clock."""
    config = config.copy()
    config.worker.block_when_full = True
    callback_ms = []
    callback_cpu_ms = []
    apply_switch_interval(config.worker)
    with ThreadedPipeline(PlaceRecognitionPipeline(config)) as pipeline:
        cpu_start = time.process_time()
        for frame in frames:
            t, c = time.perf_counter(), time.thread_time()
            pipeline.process_scan(Scan(frame.stamp, frame.points[:, :3], frame.times))
            callback_ms.append((time.perf_counter() - t) * 1000.0)
            callback_cpu_ms.append((time.thread_time() - c) * 1000.0)
        pipeline.flush()
        pipeline.wait_idle(None)
        cpu_s = time.process_time() - cpu_start
        stats = pipeline.stats()
    return {
        "callback_ms": np.array(callback_ms),
        "callback_cpu_ms": np.array(callback_cpu_ms),
        "cpu_s": cpu_s,
        "stats": stats,
    }


def search_bench(sizes: list[int], dim: int = 512, queries: int = 20) -> list[tuple[int, str, float, float]]:
    """(size, index, build s, median search ms) for each size and index kind."""
    rows = []
    rng = np.random.default_rng(0)
    for n in sizes:
        for kind in ("exact", "faiss", "faiss_ivf"):
            try:
                if kind != "exact":
                    import faiss  # noqa: F401
            except ImportError:
                rows.append((n, kind, float("nan"), float("nan")))
                continue
            db = DescriptorDatabase(dim, "bench", index=kind, ivf_nlist=min(1024, max(16, n // 256)))
            chunk = 100_000
            for s in range(0, n, chunk):
                m = min(chunk, n - s)
                x = rng.standard_normal((m, dim), dtype=np.float32)
                x /= np.linalg.norm(x, axis=1, keepdims=True)
                db.add_batch(x, [DatabaseEntry(stamp=float(s + i), distance=float(s + i)) for i in range(m)])
            mask = np.zeros(n, bool)
            mask[-30:] = True  # the recent submaps the pipeline excludes
            q = rng.standard_normal((queries, dim), dtype=np.float32)
            t = time.perf_counter()
            db.search(q[0], 5, exclude=mask)  # builds / trains the index
            build = time.perf_counter() - t
            times = []
            for v in q[1:]:
                t = time.perf_counter()
                db.search(v, 5, exclude=mask)
                times.append((time.perf_counter() - t) * 1000.0)
            rows.append((n, kind, build, float(np.median(times))))
            print(f"  search {n:>8d} entries  {kind:<9s}  index build {build:6.2f} s  median {rows[-1][3]:8.2f} ms")
            print(f"    rss {rss_mb():.0f} MiB", flush=True)
            del db
            gc.collect()
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds of 10 Hz drive to replay (default 30)")
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--backend", default="spherevlad++")
    parser.add_argument("--rate", type=float, default=1.0, help="real-time factor (default 1)")
    parser.add_argument("--db-sizes", default="10000,1000000")
    parser.add_argument("--params", default=None, help="pipeline params file (default config/<sensor>.yaml)")
    parser.add_argument("--skip-replay", action="store_true")
    args = parser.parse_args()

    print(f"rss at start {rss_mb():.0f} MiB")
    if not args.skip_replay:
        from spherevlad_ros.sim.simulation import simulate_drive

        speed = 8.0
        t = time.perf_counter()
        drive = simulate_drive(
            "urban", args.sensor, seed=1, length=speed * args.seconds, revisit="both", motion_distortion=True
        )
        frames = drive.frames
        pts = np.mean([len(f.points) for f in frames])
        print(f"simulated {len(frames)} {args.sensor} scans ({pts:.0f} points each) in {time.perf_counter() - t:.0f} s")
        params = args.params or str(Path(__file__).resolve().parent.parent / "config" / f"{args.sensor}.yaml")

        def make_config() -> PipelineConfig:
            overrides = {"descriptor.backend": args.backend}
            if params == "none" or not Path(params).exists():
                return PipelineConfig.from_dict(overrides)
            return PipelineConfig.from_file(params, overrides)

        config = make_config()
        source = params if Path(params).exists() else "built-in defaults"
        print(f"pipeline parameters: {source}; odometry {config.odometry}")
        off = offline_replay(frames, make_config())
        cb, st = off["callback_ms"], off["stats"]
        print("offline (as fast as possible, blocking queue): per stage")
        print(f"  callback (odometry + submaps) median {np.median(cb):.1f} ms, p99 {np.percentile(cb, 99):.1f} ms")
        cpu = off["callback_cpu_ms"]
        print(f"  callback CPU time median {np.median(cpu):.1f} ms, p99 {np.percentile(cpu, 99):.1f} ms")
        print(f"  process CPU time {off['cpu_s']:.1f} s, {1000.0 * off['cpu_s'] / len(frames):.1f} ms per scan")
        print(
            f"  worker per submap (encode + search + verification): mean {st['worker_ms_mean']} ms, "
            f"max {st['worker_ms_max']} ms; encode mean {st['encode_ms_mean']} ms; {st['submaps']} submaps, "
            f"{st['candidates']} candidates"
        )
        res = realtime_replay(frames, make_config(), args.rate)
        cb = np.array(res["callback_ms"])
        lat = np.array(res["latency_ms"])
        st = res["stats"]
        print(f"real-time replay at {args.rate:g}x, backend {args.backend} (trained model: {res['model_trained']})")
        print(f"  scans {res['scans']}, dropped {res['dropped']} ({100.0 * res['dropped'] / res['scans']:.1f} %)")
        print(
            f"  callback time median {np.median(cb):.1f} ms, p99 {np.percentile(cb, 99):.1f} ms, max {cb.max():.1f} ms"
        )
        cpu = np.array(res["callback_cpu_ms"])
        print(f"  callback CPU time median {np.median(cpu):.1f} ms, p99 {np.percentile(cpu, 99):.1f} ms")
        print(f"  process CPU time {res['cpu_s']:.1f} s, {1000.0 * res['cpu_s'] / res['scans']:.1f} ms per scan")
        print(
            f"  submaps {st['submaps']} (queue drops {st['submaps_dropped']}), encode mean {st['encode_ms_mean']} ms, "
            f"candidates {st['candidates']}"
        )
        if len(lat):
            print(f"  submap completion -> candidate: median {np.median(lat):.1f} ms, max {lat.max():.1f} ms")
        else:
            print("  submap completion -> candidate: no candidate in this drive")
        print(f"  rss over the replay (MiB, every 50 scans): {res['rss_series']}")
        warnings = {k: v for k, v in st.items() if k.startswith("warnings.")}
        print(f"  warnings: {warnings or 'none'}")
    sizes = [int(s) for s in args.db_sizes.split(",") if s]
    print("database search (512-D, top-5, 30 recent excluded):")
    search_bench(sizes)
    print(f"peak rss {peak_rss_mb():.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
