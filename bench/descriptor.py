"""Benchmark: points -> SphereVLAD++ descriptor through a TorchScript model file.

Prints, for a 100k-point submap on one CPU thread (target: at most 5 ms median end to end): projection,
encoder (panorama -> descriptor) and end-to-end latency; batch throughput; model file load time; and the
same on CUDA when available. Uses the shipped model file if present, else an untrained one (same cost).

    .venv/bin/python bench/descriptor.py [--model PATH] [--points 100000] [--repeats 50] [--threads 1]
        [--default-allocator]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from spherevlad_ros.core.allocator import INFERENCE_HEAP_KEPT, retain_freed_memory
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.model import default_model_path, export_untrained_model, load_model


def synthetic_submap(n: int, seed: int = 0) -> np.ndarray:
    """A street-like cloud within 50 m: ground, two facades and clutter (projection cost depends on N only)."""
    rng = np.random.default_rng(seed)
    parts = []
    k = n // 4
    parts.append(np.column_stack([rng.uniform(-50, 50, k), rng.uniform(-12, 12, k), rng.normal(-1.7, 0.05, k)]))
    for side in (-12.0, 12.0):
        parts.append(np.column_stack([rng.uniform(-50, 50, k), np.full(k, side), rng.uniform(-1.7, 15, k)]))
    rest = n - 3 * k
    parts.append(rng.uniform(-40, 40, size=(rest, 3)))
    return np.concatenate(parts).astype(np.float32)


def timed(fn, repeats: int, warmup: int = 5) -> list[float]:
    """Wall-clock milliseconds of `repeats` calls after `warmup` calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append((time.perf_counter() - start) * 1e3)
    return out


def report(label: str, ms: list[float]) -> None:
    ms = sorted(ms)
    p90 = ms[int(0.9 * (len(ms) - 1))]
    print(f"  {label:38s} median {statistics.median(ms):8.3f} ms   p90 {p90:8.3f} ms   min {ms[0]:8.3f} ms")


def bench_device(path: Path, device: str, points: np.ndarray, repeats: int, batch: int) -> None:
    model = load_model(path, device=device)
    tensor = torch.from_numpy(points).to(model.device)
    size = 2 * model.projection.bandwidth
    panorama = model.module.project(tensor)[None, None]

    def sync() -> None:
        if model.device.type == "cuda":
            torch.cuda.synchronize()

    print(f"device {model.device} ({torch.get_num_threads()} thread(s)), {len(points)} points, model {model.name}")
    with torch.inference_mode():
        report("projection (torch, in the model file)", timed(lambda: (model.module.project(tensor), sync()), repeats))
        report(
            "encoder (panorama -> descriptor)",
            timed(lambda: (model.module.encode_panoramas(panorama), sync()), repeats),
        )
        report("end to end: numpy points -> numpy desc", timed(lambda: model.encode_points(points), repeats))
        panoramas = panorama.expand(batch, 1, size, size).contiguous()
        ms = timed(lambda: (model.module.encode_panoramas(panoramas), sync()), max(5, repeats // 5))
        print(
            f"  batch {batch} panoramas: {statistics.median(ms):.2f} ms"
            f" -> {batch / statistics.median(ms) * 1e3:.0f} panoramas/s"
        )
        clouds = [points] * batch
        ms = timed(lambda: model.encode_batch(clouds), max(3, repeats // 10), warmup=1)
        print(f"  batch {batch} submaps (projection + encoder): {batch / statistics.median(ms) * 1e3:.0f} submaps/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="model file (default: shipped, else untrained)")
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument(
        "--default-allocator", action="store_true", help="leave glibc's malloc as it is (the node keeps freed memory)"
    )
    args = parser.parse_args()
    set_torch_threads(args.threads)
    retained = not args.default_allocator and retain_freed_memory(INFERENCE_HEAP_KEPT)
    print(f"allocator: {'freed memory kept for reuse, as the node and the CLI run' if retained else 'glibc default'}")
    with tempfile.TemporaryDirectory() as tmp:
        path = args.model or default_model_path()
        if not path.is_file():
            path = Path(tmp) / "untrained.pt"
            export_untrained_model(path, "spherevlad++", seed=0)
            print(f"(no shipped model: using an untrained one at {path})")
        loads = timed(lambda: load_model(path, device="cpu"), 5, warmup=1)
        print(f"model file {path.name}: {path.stat().st_size / 1e6:.2f} MB")
        report("load_model (verify + first run), CPU", loads)
        points = synthetic_submap(args.points)
        bench_device(path, "cpu", points, args.repeats, args.batch)
        if torch.cuda.is_available():
            bench_device(path, "cuda", points, args.repeats, args.batch)


if __name__ == "__main__":
    main()
