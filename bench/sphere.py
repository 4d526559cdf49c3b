"""Latency, roofline figures and peak memory of the spherical encoder (SphereVLAD++'s conv blocks at b = 32) on CPU.

Prints, per thread count and batch: per-layer and whole-encoder latency, forward (eval, no_grad) and forward +
backward (train mode), as median and minimum over repeats (min is the best estimate of uncontended time on a
shared machine); per layer the forward's GEMM FLOPs (torch.profiler), the achieved GFLOP/s and the share of its
time spent outside GEMMs; the invariant network's encoder (8 rolled copies, see model/network.py) and both
networks end to end at batch 1; above batch 8 the invariant SphereVLAD++'s training pass (forward + backward, the
shipped network's training cost) with its minor page faults per pass; and the peak resident-memory increase of
each whole-encoder run (fresh process). Rows "as deployed" run the inference form (BatchNorm folded, spectra
cached) scripted with TorchScript under inference_mode, as the model files do.
With --baseline REV the same encoder figures of spherevlad_ros/sphere at git revision REV are measured in the same
run, with the ratios. Freed memory is kept for reuse, as training does (`core/allocator.py`; --default-allocator
leaves glibc's malloc as it is).
Run: .venv/bin/python bench/sphere.py [--repeats N] [--threads 1 2] [--batches 1 8 22] [--baseline REV]
"""

from __future__ import annotations

import argparse
import importlib
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile

from spherevlad_ros.core.allocator import retain_freed_memory
from spherevlad_ros.core.threads import limit_blas_threads
from spherevlad_ros.model import build_model
from spherevlad_ros.sphere import inference_blocks, official_conv_blocks

BANDWIDTH = 32
CPU_TIME = False
GEMMS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::matmul")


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


def _deployed(module: nn.Module, x: torch.Tensor) -> Callable[[], object]:
    """module scripted and run under inference_mode, as a model file runs its network (model/model_file.py)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated upstream, still supported
        scripted = torch.jit.script(module)

    def run() -> object:
        with torch.inference_mode():
            return scripted(x)

    return run


def _forward_backward(module: nn.Module, x: torch.Tensor) -> Callable[[], object]:
    x = x.clone().requires_grad_(x.dim() == 5)  # intermediate blocks also propagate to their input

    def run() -> object:
        module.zero_grad(set_to_none=True)
        y = module(x)
        y.backward(torch.ones_like(y))
        return y

    return run


def _roofline(module: nn.Module, x: torch.Tensor) -> tuple[float, float]:
    """(GEMM GFLOP of one forward, share of its profiled self time outside GEMMs)."""
    with torch.no_grad():
        module(x)
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
            module(x)
    events = prof.key_averages()
    flops = sum(e.flops for e in events if e.key in GEMMS)
    total = sum(e.self_cpu_time_total for e in events)
    gemm = sum(e.self_cpu_time_total for e in events if e.key in GEMMS)
    return flops / 1e9, 1.0 - gemm / total if total else float("nan")


def _baseline_blocks(rev: str) -> Callable[[int], nn.ModuleList]:
    """official_conv_blocks of spherevlad_ros/sphere at git revision `rev` (imported from a temporary copy)."""
    root = Path(__file__).resolve().parent.parent
    files = subprocess.run(
        ["git", "-C", str(root), "ls-tree", "--name-only", rev, "spherevlad_ros/sphere/"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    tmp = Path(tempfile.mkdtemp(prefix="sphere-baseline-"))
    package = tmp / "sphere_baseline"
    package.mkdir()
    for name in files:
        text = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{name}"], capture_output=True, text=True)
        (package / Path(name).name).write_text(text.stdout)
    sys.path.insert(0, str(tmp))
    return importlib.import_module("sphere_baseline").official_conv_blocks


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


class _Grid(nn.Module):
    """The encoder part of a network (its encode_grid), as a module for timing."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.encode_grid(x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 22])
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    parser.add_argument("--cpu-time", action="store_true", help="time with the thread's CPU clock (1 thread only)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--baseline", help="git revision whose sphere package is timed alongside (e.g. HEAD~3)")
    parser.add_argument(
        "--default-allocator",
        action="store_true",
        help="leave glibc's malloc as it is (training keeps freed memory for reuse: core/allocator.py)",
    )
    args = parser.parse_args()
    baseline = _baseline_blocks(args.baseline) if args.baseline else None
    global CPU_TIME
    CPU_TIME = args.cpu_time
    if CPU_TIME and args.threads != [1]:
        parser.error("--cpu-time measures one thread: use it with --threads 1")
    results: list[dict] = []
    limit_blas_threads()  # torch's threads only: numpy's BLAS pool (used to build the constants) spins otherwise
    # Calibration, to compare figures across machines and loads: a 512^3 float32 GEMM and a 64 MiB copy.
    torch.set_num_threads(1)
    a, big = torch.randn(512, 512), torch.randn(16 * 2**20)
    target = torch.empty_like(big)
    gemm = _time(lambda: a @ a, 10)[1]
    copy = _time(lambda: target.copy_(big), 5)[1]
    fresh = _time(lambda: big.clone(), 5)[1]  # into new pages: what a fresh allocation of that size costs
    print(
        f"calibration (1 thread, min): 512^3 sgemm {gemm:.2f} ms = {2 * 512**3 / gemm / 1e6:.0f} GFLOP/s, "
        f"64 MiB copy {copy:.1f} ms = {2 * 64 / 1024 / copy * 1e3:.1f} GiB/s (read + write), "
        f"into fresh pages {fresh:.1f} ms = {2 * 64 / 1024 / fresh * 1e3:.1f} GiB/s"
    )
    retained = False if args.default_allocator else retain_freed_memory()
    print(f"allocator: {'freed memory kept for reuse, as training runs' if retained else 'glibc default'}")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch in args.batches:
            repeats = args.repeats if batch == 1 else max(3, args.repeats // 4)
            encoder = official_conv_blocks(BANDWIDTH)
            xs = _inputs(encoder.eval(), batch)
            whole = nn.Sequential(*encoder)
            rows = []
            roof = []
            for i, (block, x) in enumerate(zip(encoder, xs, strict=True)):
                conv = block[0]
                block.eval()
                fwd = _time(_forward(conv, x), repeats)
                gflop, other = _roofline(conv, x)
                roof.append((f"conv{i + 1}", gflop, gflop / fwd[1] * 1e3, other))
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
            rows.append(("encoder, as deployed (+ TorchScript)", _time(_deployed(fast, xs[0]), repeats), (0.0, 0.0)))
            if baseline is not None:
                old = nn.Sequential(*baseline(BANDWIDTH))
                old.load_state_dict(whole.state_dict())
                old_fwd = _time(_forward(old.eval(), xs[0]), repeats)
                old_bwd = _time(_forward_backward(old.train(), xs[0]), repeats)
                rows.append((f"encoder at {args.baseline}", old_fwd, old_bwd))
                print(
                    f"\nthreads={threads} batch={batch}: encoder {old_fwd[1] / fwd[1]:.2f}x faster forward, "
                    f"{old_bwd[1] / bwd[1]:.2f}x forward+backward than at {args.baseline} (min times, same run)"
                )
            faults = None
            if batch > 8:  # a training pass of the shipped network: its largest activations are the 2 conv1 copies
                run = _forward_backward(build_model("spherevlad++", BANDWIDTH, variant="invariant").train(), xs[0])
                run()  # the first pass faults in what the next ones reuse
                before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                train_pass = _time(run, repeats)
                faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / (repeats + 2)
                rows.append(("SphereVLAD++ invariant, training pass", (0.0, 0.0), train_pass))
            if batch <= 8:
                x0 = xs[0][:1]
                for variant in ("official", "invariant"):
                    net = build_model("spherevlad++", BANDWIDTH, variant=variant).eval()
                    if variant == "invariant":
                        rows.append(("invariant encoder (8 rolled copies)", _time(
                            _forward(_Grid(net), x0), repeats), (0.0, 0.0)))  # fmt: skip
                    rows.append((f"SphereVLAD++ {variant}, batch 1, descriptor", _time(
                        _forward(net, x0), repeats), (0.0, 0.0)))  # fmt: skip
                    deployed = net.for_inference()
                    if variant == "invariant":
                        rows.append(("  the same encoder, as deployed", _time(
                            _deployed(_Grid(deployed), x0), repeats), (0.0, 0.0)))  # fmt: skip
                    rows.append(("  the same descriptor, as deployed", _time(
                        _deployed(deployed, x0), repeats), (0.0, 0.0)))  # fmt: skip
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
            if faults is not None:
                print(f"  minor page faults per training pass of the invariant network: {faults:.0f}")
                results.append({"threads": threads, "batch": batch, "layer": "invariant training pass",
                                "minor_faults": faults})  # fmt: skip
            print(f"  {'layer (forward)':38s} {'GEMM GFLOP':>10s} {'GFLOP/s':>8s} {'time outside GEMMs':>19s}")
            for name, gflop, rate, other in roof:
                print(f"  {name:38s} {gflop:10.4f} {rate:8.1f} {other:18.0%}")
                results.append({"threads": threads, "batch": batch, "layer": name, "gflop": gflop, "gflops": rate,
                                "outside_gemm": other})  # fmt: skip
            print(f"  peak memory increase: forward {mem_f:.1f} MiB, forward+backward {mem_b:.1f} MiB")
            results.append({"threads": threads, "batch": batch, "peak_mib_fwd": mem_f, "peak_mib_fwd_bwd": mem_b})
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
