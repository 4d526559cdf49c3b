"""The selection score of the training rounds (docs/model_card.md, rounds 6-10), for candidate model files.

score = mean of three R@1 figures (%), all on selection data, none held out:

- validation same and validation reverse: the natural revisits of six simulated drives that no training recipe
  uses (urban VLP-16 301, suburban HDL-64E 302, campus OS1-64 303, urban OS1-128 304, village HDL-64E 305, highway
  OS1-64 306; 400 m, a sweep every 2 m), pooled per direction, as `spherevlad evaluate --sets revisits` (with the
  one-sided queries the node makes, so rounds 6-14's scores, computed without them, are not comparable: the
  shipped SphereVLAD++ scores 94.09 without and 97.90 with them);
- KITTI 00-02 density: the mean of the five density cells of `bench/place_recognition.py --query-sequences 00 01
  02` (the training sequences).

The rule that uses it: a candidate replaces the shipped file only with a lead of at least 0.5 points; held-out
figures are computed after the choice. Prints a table (and with --json writes the figures).

With --perturbed a fourth figure joins the mean: the same drives' perturbed queries (+-3 m, +-30 deg) and offset
queries (0 / 1 / 2 / 3 m at a random yaw), at most 40 per set and drive, full submaps, pooled into one R@1 (the
4-figure score is not comparable with the 3-figure one; docs/model_card.md says which rounds use it). With --render
a fifth: the same drives' perturbed and 0 / 2 / 4 / 5 m offset queries ray cast again by the simulator from the
moved poses (a new beam pattern and occlusions), pooled (round 25 on).

    .venv/bin/python bench/selection.py --model spherevlad_ros/models/spherevlad++.pt --model runs/x.pt [--json OUT]
        [--perturbed [--render]] [--shifted-queries-m M] [--shifted-rings N]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from spherevlad_ros.cli.evaluate import _default_cache
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.evaluation import sources
from spherevlad_ros.evaluation.protocol import ProtocolConfig, evaluate_descriptor, prepare

VALIDATION_DRIVES = (
    ("urban", "vlp16", 301),
    ("suburban", "hdl64", 302),
    ("campus", "os1_64", 303),
    ("urban", "os1_128", 304),
    ("village", "hdl64", 305),
    ("highway", "os1_64", 306),
)


def _pooled(models: list[Path], config: ProtocolConfig, bucket: Callable[[str], str | None]) -> dict:
    """Per model and bucket: [found, queries] over the validation drives; `bucket` maps a set name to its bucket
    (None: not counted)."""
    descriptors = {str(m): SphereVladDescriptor(m, device="cpu") for m in models}
    out: dict[str, dict[str, list[int]]] = {str(m): {} for m in models}
    for preset, sensor, seed in VALIDATION_DRIVES:
        src = sources.sim_source(preset, sensor, seed, 400.0, "both", 2.0)
        data = prepare(
            src.frames,
            config,
            cache_dir=_default_cache(),
            fingerprint=src.fingerprint,
            progress=False,
            renderer_factory=src.renderer_factory,
        )
        for key, descriptor in descriptors.items():
            for name, figures in evaluate_descriptor(descriptor, data, config)["sets"].items():
                target = bucket(name)
                if target is not None:
                    counts = out[key].setdefault(target, [0, 0])
                    counts[0] += round(figures["recall_at_1"] * figures["queries"])
                    counts[1] += figures["queries"]
    return out


def _pooled_all(models: list[Path], config: ProtocolConfig) -> dict[str, list[int]]:
    """Per model: [found, queries] of every query set of `config` on the validation drives, pooled into one."""
    out = _pooled(models, config, lambda _name: "all")
    return {key: counts.get("all", [0, 0]) for key, counts in out.items()}


def validation_revisits(models: list[Path], shifted_m: float = 2.0, rings: int = 1) -> dict[str, dict[str, list[int]]]:
    """Per model: [found, queries] of the pooled same- and reverse-direction revisits of the validation drives."""
    directions = {"revisits_same": "same", "revisits_reverse": "reverse"}
    out = _pooled(
        models, ProtocolConfig(sets=("revisits",), shifted_queries_m=shifted_m, shifted_rings=rings), directions.get
    )
    return {key: {d: counts.get(d, [0, 0]) for d in ("same", "reverse")} for key, counts in out.items()}


def validation_perturbed(models: list[Path], shifted_m: float = 2.0, rings: int = 1) -> dict[str, list[int]]:
    """Per model: [found, queries] of the validation drives' perturbed and offset queries, pooled."""
    config = ProtocolConfig(
        sets=("perturbed", "offset"), max_queries=40, shifted_queries_m=shifted_m, shifted_rings=rings
    )
    return _pooled_all(models, config)


def validation_rendered(models: list[Path], shifted_m: float = 2.0, rings: int = 1) -> dict[str, list[int]]:
    """Per model: [found, queries] of the validation drives' perturbed and 0 / 2 / 4 / 5 m offset queries ray cast
    again from the moved poses (query_source "render"), pooled."""
    config = ProtocolConfig(
        sets=("perturbed", "offset"),
        max_queries=40,
        shifted_queries_m=shifted_m,
        shifted_rings=rings,
        query_source="render",
        offset_sweep_m=(0.0, 2.0, 4.0, 5.0),
        snr_submaps=0,
    )
    return _pooled_all(models, config)


def kitti_density(model: Path) -> dict[str, float]:
    """R@1 (%) per density cell of the model on KITTI 00-02 queries (bench/place_recognition.py)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "kitti.json"
        bench = Path(__file__).resolve().parent / "place_recognition.py"
        cmd = [sys.executable, str(bench), "--model", str(model), "--query-sequences", "00", "01", "02"]
        subprocess.run([*cmd, "--json", str(report)], check=True, stdout=subprocess.DEVNULL)
        figures = json.loads(report.read_text())
    label = next(iter(figures["descriptors"]))
    return {cell: 100.0 * f["recall_at_1"] for cell, f in figures["density"][label].items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, action="append", required=True, help="candidate model file (repeatable)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    p.add_argument("--perturbed", action="store_true", help="add the perturbed and offset queries as a 4th figure")
    p.add_argument("--render", action="store_true", help="add the re-rendered perturbed and offset queries (5th)")
    p.add_argument(
        "--shifted-queries-m", type=float, default=2.0, help="queries' shifted centres, as the node (0: none)"
    )
    p.add_argument("--shifted-rings", type=int, default=1, help="rings of shifted centres, as the node's (default 1)")
    args = p.parse_args()
    if args.render and not args.perturbed:
        p.error("--render is the fifth figure: give --perturbed too")
    set_torch_threads(1)
    revisits = validation_revisits(args.model, args.shifted_queries_m, args.shifted_rings)
    perturbed = validation_perturbed(args.model, args.shifted_queries_m, args.shifted_rings) if args.perturbed else {}
    rendered = validation_rendered(args.model, args.shifted_queries_m, args.shifted_rings) if args.render else {}
    rows = {}
    extra = f" {'perturbed':>10}" if args.perturbed else ""
    extra += f" {'rendered':>10}" if args.render else ""
    print(f"{'candidate':<60} {'same':>10} {'reverse':>10} {'00-02 density':>14}{extra} {'score':>7}")
    for model in args.model:
        (same, n_same), (rev, n_rev) = revisits[str(model)]["same"], revisits[str(model)]["reverse"]
        density = kitti_density(model)
        figures = [100.0 * same / max(n_same, 1), 100.0 * rev / max(n_rev, 1), sum(density.values()) / len(density)]
        row: dict = {"same": [same, n_same], "reverse": [rev, n_rev], "density": density}
        if args.perturbed:
            found, queries = perturbed[str(model)]
            figures.append(100.0 * found / max(queries, 1))
            row["perturbed"] = [found, queries]
        if args.render:
            found, queries = rendered[str(model)]
            figures.append(100.0 * found / max(queries, 1))
            row["rendered"] = [found, queries]
        row["score"] = score = sum(figures) / len(figures)
        rows[str(model)] = row
        cells = " ".join(f"{f:10.1f}" for f in figures[:2]) + f" {figures[2]:14.1f}"
        cells += "".join(f" {f:10.1f}" for f in figures[3:])
        print(f"{model!s:<60} {cells} {score:7.2f}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
