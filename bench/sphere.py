"""Latency and peak memory of the spherical encoder (SphereVLAD++'s four conv blocks at b = 32) on CPU.

Prints, for 1 and 2 threads: per-layer and whole-encoder latency at batch 1 and 22, forward (eval, no_grad) and
forward + backward (train mode), as median and minimum over repeats (min is the best estimate of uncontended time
on a shared machine), and the peak resident-memory increase of each whole-encoder run (measured in a fresh process).
Run: .venv/bin/python bench/sphere.py [--repeats N] [--threads 1 2] [--batches 1 22]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch
from torch import nn

from spherevlad_ros.sphere import inference_blocks, official_conv_blocks

BANDWIDTH = 32
CPU_TIME = False


def _time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, min) time of fn in milliseconds after two warm-up calls: wall time, or with --cpu-time the
    CPU time of the calling thread (1 thread only; robust to other processes on a shared machine)."""
    clock = time.thread_time if CPU_TIME else time.perf_counter
    fn()
    fn()
    samples = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        samples.append((clock() - t0) * 1e3)
    return statistics.median(samples), min(samples)


def _inputs(encoder: nn.ModuleList, batch: int) -> list[torch.Tensor]:
    """The input of every block for a random panorama batch."""
    xs = [torch.randn(batch, 1, 2 * BANDWIDTH, 2 * BANDWIDTH)]
    with torch.no_grad():
        for block in encoder:
            xs.append(block(xs[-1]))
    return xs[:-1]


def _forward(module: nn.Module, x: torch.Tensor) -> Callable[[], object]:
    def run() -> object:
        with torch.no_grad():
            return module(x)

    return run


def _forward_backward(module: nn.Module, x: torch.Tensor) -> Callable[[], object]:
    x = x.clone().requires_grad_(x.dim() == 5)  # intermediate blocks also propagate to their input

    def run() -> object:
        module.zero_grad(set_to_none=True)
        y = module(x)
        y.backward(torch.ones_like(y))
        return y

    return run


def _peak_memory(threads: int, batch: int, backward: bool) -> float:
    """Peak RSS increase (MiB) of one whole-encoder pass, in a fresh process, from Linux's resettable VmHWM."""
    code = f"""
import sys, torch
sys.path.insert(0, {str(Path(__file__).resolve().parent.parent)!r})
from spherevlad_ros.sphere import official_conv_blocks
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1024
torch.set_num_threads({threads})
enc = torch.nn.Sequential(*official_conv_blocks({BANDWIDTH})).train({backward})
x = torch.randn({batch}, 1, {2 * BANDWIDTH}, {2 * BANDWIDTH})
with torch.no_grad():
    torch.nn.Sequential(*official_conv_blocks(8)).eval()(torch.randn(1, 1, 16, 16))  # load kernels / libraries
open("/proc/self/clear_refs", "w").write("5")  # reset the high-water mark to the current RSS
before = status("VmRSS")
if {backward}:
    enc(x).sum().backward()
else:
    with torch.no_grad():
        enc(x)
print(status("VmHWM") - before)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    try:
        return float(out.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return float("nan")  # not Linux, or /proc not writable


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 22])
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    parser.add_argument("--cpu-time", action="store_true", help="time with the thread's CPU clock (1 thread only)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    args = parser.parse_args()
    global CPU_TIME
    CPU_TIME = args.cpu_time
    if CPU_TIME and args.threads != [1]:
        parser.error("--cpu-time measures one thread: use it with --threads 1")
    results: list[dict] = []
    # Calibration, to compare figures across machines and loads: a 512^3 float32 GEMM and a 64 MiB copy.
    torch.set_num_threads(1)
    a, big = torch.randn(512, 512), torch.randn(16 * 2**20)
    gemm = _time(lambda: a @ a, 10)[1]
    copy = _time(lambda: big.clone(), 5)[1]
    print(
        f"calibration (1 thread, min): 512^3 sgemm {gemm:.2f} ms = {2 * 512**3 / gemm / 1e6:.0f} GFLOP/s, "
        f"64 MiB copy {copy:.1f} ms = {2 * 64 / 1024 / copy * 1e3:.1f} GiB/s (read + write)"
    )
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch in args.batches:
            repeats = args.repeats if batch == 1 else max(3, args.repeats // 4)
            encoder = official_conv_blocks(BANDWIDTH)
            xs = _inputs(encoder.eval(), batch)
            whole = nn.Sequential(*encoder)
            rows = []
            for i, (block, x) in enumerate(zip(encoder, xs, strict=True)):
                conv = block[0]
                block.eval()
                fwd = _time(_forward(conv, x), repeats)
                block.train()
                bwd = _time(_forward_backward(conv, x), repeats)
                rows.append((f"conv{i + 1} {type(conv).__name__} b {conv.b_in}->{conv.b_out}", fwd, bwd))
            whole.eval()
            fwd = _time(_forward(whole, xs[0]), repeats)
            whole.train()
            bwd = _time(_forward_backward(whole, xs[0]), repeats)
            rows.append(("encoder (4 blocks + BN + ReLU)", fwd, bwd))
            fast = nn.Sequential(*inference_blocks(encoder.eval()))
            rows.append(("encoder, inference_blocks (BN folded)", _time(_forward(fast, xs[0]), repeats), (0.0, 0.0)))
            mem_f = mem_b = float("nan")
            if not args.no_memory:
                mem_f = _peak_memory(threads, batch, backward=False)
                mem_b = _peak_memory(threads, batch, backward=True)
            clock = "thread CPU time" if CPU_TIME else "wall time"
            print(f"\nthreads={threads} batch={batch}  ({clock}, ms: median / min over {repeats} runs)")
            print(f"  {'layer':38s} {'forward':>17s} {'forward+backward':>19s}")
            for name, (fm, fmin), (bm, bmin) in rows:
                print(f"  {name:38s} {fm:8.2f} / {fmin:6.2f} {bm:10.2f} / {bmin:6.2f}")
                results.append(
                    {
                        "threads": threads,
                        "batch": batch,
                        "layer": name,
                        "fwd_ms": fm,
                        "fwd_min_ms": fmin,
                        "fwd_bwd_ms": bm,
                        "fwd_bwd_min_ms": bmin,
                    }
                )
            print(f"  peak memory increase: forward {mem_f:.1f} MiB, forward+backward {mem_b:.1f} MiB")
            results.append({"threads": threads, "batch": batch, "peak_mib_fwd": mem_f, "peak_mib_fwd_bwd": mem_b})
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
