"""Simulation speed and memory: HDL-64 sweeps per second (target >= 10/s on one thread), world generation time,
and the peak resident memory of `spherevlad simulate` against the drive length (frames are streamed to the
writers, so it should stay flat).

The rate is counted in CPU time of the rendering thread (time.thread_time), with numerical libraries held to one
thread, so it says what one core does whatever else runs on the machine; the process CPU time beside it shows
that no other thread helped. Wall-clock time is printed too, but on a shared machine it measures the load.

Run: .venv/bin/python bench/simulate.py [--scans 50] [--preset urban] [--sensor hdl64] [--lengths 50,100,200]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported: one thread

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from spherevlad_ros.sim import simulate_drive  # noqa: E402


def _peak_rss_of_simulate(length: float, preset: str, sensor: str) -> tuple[float, float, int]:
    """(peak RSS MiB, wall s, frames) of one `spherevlad simulate` run writing an MCAP bag, in a fresh process."""
    with tempfile.TemporaryDirectory() as tmp:
        code = (
            "import sys, resource, json; from spherevlad_ros.cli import main; "
            f"rc = main(['simulate', '--preset', {preset!r}, '--sensor', {sensor!r}, '--length', '{length}', "
            f"'--out', {tmp!r} + '/o', '--no-progress']); "
            "print('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)"
        )
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t
    peak = next(int(line.split()[1]) for line in out.stdout.splitlines() if line.startswith("PEAK"))
    frames = int(next(line for line in out.stdout.splitlines() if '"frames"' in line).split(":")[1].strip(" ,"))
    return peak / 1024.0, wall, frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scans", type=int, default=50)
    ap.add_argument("--preset", default="urban")
    ap.add_argument("--sensor", default="hdl64")
    ap.add_argument("--lengths", default="50,100,200", help="drive lengths (m) for the peak-memory runs; '' = none")
    args = ap.parse_args()

    t = time.perf_counter()
    drive = simulate_drive(args.preset, args.sensor, seed=0, length=args.scans * 1.0 + 10.0)
    t_plan = time.perf_counter() - t
    t = time.perf_counter()
    drive.world.raycaster  # noqa: B018 - builds the Embree scene
    t_bvh = time.perf_counter() - t
    drive.scan(0)  # warm-up
    n = min(args.scans, len(drive) - 1)
    t, c, th = time.perf_counter(), time.process_time(), time.thread_time()
    n_points = [len(drive.scan(k).points) for k in range(1, n + 1)]
    t_render, c_render, th_render = time.perf_counter() - t, time.process_time() - c, time.thread_time() - th
    print(
        f"machine: {os.cpu_count()} cpus, load average {os.getloadavg()[0]:.1f}; "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"
    )
    print(
        f"world {args.preset} {drive.world.size:.0f} m: {drive.world.faces.shape[0]} triangles, "
        f"{len(drive.world.slots)} changing objects; town, route and visits in {t_plan:.2f} s, "
        f"Embree scene built in {t_bvh:.2f} s"
    )
    rate = n / th_render
    print(
        f"{args.sensor}, full default sweeps (motion distortion, changes, road users, artefacts), one thread: "
        f"{rate:.1f} scans/s of thread CPU time ({th_render / n * 1e3:.0f} ms per scan; process CPU "
        f"{c_render / n * 1e3:.0f} ms; wall {t_render / n * 1e3:.0f} ms), {n} scans, {np.mean(n_points):.0f} "
        f"points/scan: {'meets' if rate >= 10.0 else 'BELOW'} the 10 scans/s target"
    )
    lengths = [float(x) for x in args.lengths.split(",") if x.strip()]
    if lengths:
        print("| length | frames | peak RSS | wall |")
        print("|---|---|---|---|")
        for length in lengths:
            peak, wall, frames = _peak_rss_of_simulate(length, args.preset, args.sensor)
            print(f"| {length:.0f} m | {frames} | {peak:.0f} MiB | {wall:.0f} s |")


if __name__ == "__main__":
    main()
