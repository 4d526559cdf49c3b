"""Training throughput of SphereVLAD++ / SphereVLAD on CPU (2 threads): tuples per second and peak memory.

Tuples are the paper's (1 anchor, 2 positives, 18 negatives, 1 other) on stand-in panoramas (the network's
cost does not depend on the content), batches of 2 tuples, measured for the default "max" loss with the
"cached" and "exact" hard-subset mining and for the full backward of "mean" (see TrainConfig.mining).
The "recipe" line trains as config/default_model.yaml does: cached mining, every forwarded member re-projected
from an 80k-point stand-in street at a continuous yaw and a +-3 m offset, 30-100 % of its points, re-voxelised
at one of kept / kept / 0.25 / 0.4 / 0.8 m, the height signal with 4 slices and the canonical turn, and the
consistency view: what a training step of the shipped models costs, augmentation included.
The first step (cache fill, warm-up) is not timed.

    .venv/bin/python bench/train.py [--steps 6] [--threads 2] [--bandwidth 32] [--variants invariant official]
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from descriptor import synthetic_submap

from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.model import build_model
from spherevlad_ros.model.projection import ProjectionConfig
from spherevlad_ros.training.augment import AugmentConfig, Augmenter
from spherevlad_ros.training.trainer import TrainConfig, Trainer, TupleDataset
from spherevlad_ros.training.tuples import TupleMiner

RECIPE_AUGMENT = dict(
    reproject_probability=1.0,
    max_translation=3.0,
    revoxel_choices=(0.0, 0.0, 0.25, 0.4, 0.8),
    keep_fraction=0.3,
)


def dataset(bandwidth: int, n: int = 200, recipe: bool = False) -> TupleDataset:
    rng = np.random.default_rng(0)
    angle = np.linspace(0, 4 * np.pi, n)
    pos = np.stack([np.cos(angle) * 100, np.sin(angle) * 100, np.zeros(n)], 1)
    pano = torch.from_numpy(rng.uniform(-1, 1, (n, 2 * bandwidth, 2 * bandwidth)).astype(np.float32))
    if not recipe:
        return TupleDataset(pano, TupleMiner(pos), Augmenter(AugmentConfig(reproject_probability=0.0)))
    projection = ProjectionConfig(bandwidth=bandwidth, subcolumns=4, canonical_yaw=True, signal="height")
    clouds = [synthetic_submap(80000, seed=s) for s in range(4)]  # the cost depends on the point count only
    augmenter = Augmenter(AugmentConfig(projection=projection, **RECIPE_AUGMENT))
    return TupleDataset(pano, TupleMiner(pos), augmenter, points=lambda i: clouds[i % 4], views=True)


def measure(name: str, bandwidth: int, steps: int, reduction: str, mining: str, variant: str) -> float:
    torch.manual_seed(0)
    recipe = mining == "recipe"
    mining = "cached" if recipe else mining
    consistency = 1.0 if recipe else 0.0
    cfg = TrainConfig(
        batch_tuples=2,
        max_steps=steps + 1,
        reduction=reduction,
        mining=mining,
        checkpoint_every=0,
        consistency_weight=consistency,
    )
    data = dataset(bandwidth, recipe=recipe)
    data.lazy = mining == "cached"  # as the recipe trains: only the 5 forwarded members are augmented
    trainer = Trainer(build_model(name, bandwidth, variant=variant), data, cfg)
    trainer.train()
    seconds = [h["seconds"] for h in trainer.history[1:]]  # the first step warms up caches
    return 2 * len(seconds) / sum(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bandwidth", type=int, default=32)
    parser.add_argument("--variants", nargs="+", default=["invariant", "official"], choices=["invariant", "official"])
    parser.add_argument("--no-full", action="store_true", help="only max + cached mining, bare and with the recipe")
    args = parser.parse_args()
    set_torch_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, bandwidth {args.bandwidth}, batch 2 tuples x 22")
    settings = [("max", "cached"), ("max", "recipe")]
    if not args.no_full:
        settings += [("max", "exact"), ("mean", "none")]
    for variant in args.variants:
        for name in ("spherevlad++", "spherevlad"):
            for reduction, mining in settings:
                tps = measure(name, args.bandwidth, args.steps, reduction, mining, variant)
                label = f"{reduction}, mining {mining}"
                print(f"{name:13s} {variant:10s} {label:22s} {tps:6.2f} tuples/s")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {peak:.0f} MiB")


if __name__ == "__main__":
    main()
