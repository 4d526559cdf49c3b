"""Simulation speed: HDL-64 sweeps rendered per second (target >= 10/s), plus world generation time.

Run: .venv/bin/python bench/simulate.py [--scans 50] [--preset urban] [--sensor hdl64]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from spherevlad_ros.sim import generate_world, render_scan, simulate_drive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scans", type=int, default=50)
    ap.add_argument("--preset", default="urban")
    ap.add_argument("--sensor", default="hdl64")
    ap.add_argument("--size", type=float, default=400.0)
    args = ap.parse_args()

    t = time.perf_counter()
    world = generate_world(args.preset, seed=0, size=args.size)
    t_gen = time.perf_counter() - t
    t = time.perf_counter()
    world.raycaster  # noqa: B018 - builds the Embree scene
    t_bvh = time.perf_counter() - t
    drive = simulate_drive(args.preset, args.sensor, seed=0, length=args.scans * 1.0, world=world, render=False)
    poses = drive.poses[: args.scans]
    render_scan(world, args.sensor, poses[0], rng=0)  # warm-up
    t, c = time.perf_counter(), time.process_time()
    n_points = [len(render_scan(world, args.sensor, T, rng=k)) for k, T in enumerate(poses)]
    t_render, c_render = time.perf_counter() - t, time.process_time() - c
    t = time.perf_counter()
    full = simulate_drive(args.preset, args.sensor, seed=0, length=40.0, world=world, motion_distortion=True)
    t_full = time.perf_counter() - t
    print(f"machine: {os.cpu_count()} cpus, load average {os.getloadavg()[0]:.1f}")
    print(
        f"world {args.preset} {args.size:.0f} m: {world.faces.shape[0]} triangles, generated in {t_gen:.2f} s, "
        f"Embree scene built in {t_bvh:.2f} s"
    )
    print(
        f"{args.sensor}: {len(poses) / t_render:.1f} scans/s ({len(poses)} scans, "
        f"{np.mean(n_points):.0f} points/scan, static sweeps; {c_render / len(poses) * 1e3:.0f} ms CPU per scan "
        "over all threads)"
    )
    print(f"{args.sensor} with motion distortion, full simulate_drive: {len(full.frames) / t_full:.1f} scans/s")


if __name__ == "__main__":
    main()
