"""Held-out evaluation of the default models with the evaluation toolkit (`spherevlad_ros.evaluation`).

SphereVLAD++, SphereVLAD and Scan Context run through the same protocol on the same data:

- one simulated drive per sensor from seeds never used in training: natural revisits (same / reverse
  direction) and the paper's viewpoint sweep (yaw 0 ... 180 deg, translation in [-1, 1] m);
- the real KITTI sequences held out from training, queries at a random yaw in [0, 360) deg and a translation
  in [-2, 2] m (when ../shared is present);
- the SNR diagnostic of both SphereVLAD models.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros import __version__
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.io.datasets import KittiDataset
from spherevlad_ros.model.model_file import export_untrained_model
from spherevlad_ros.training.recipe import merge

LOG = logging.getLogger(__name__)


def eval_fingerprint(spec: dict) -> str:
    """Submap-cache key of a held-out simulated drive: its arguments and the package version.

    Like the training data's key (`recipe.sim_source`) and unlike the toolkit's default (a hash of the
    simulator's code), so the held-out drives of a run stay cached while the simulator's code is edited; bump
    the package version, or clear `cache/`, when the simulator changes what it renders.
    """
    return "sim-eval:" + json.dumps({**spec, "version": __version__}, sort_keys=True)


def _descriptors(paths: dict[str, Path]) -> dict[str, Any]:
    out: dict[str, Any] = {name: SphereVladDescriptor(str(path), device="cpu") for name, path in paths.items()}
    out["scancontext"] = ScanContextDescriptor()
    return out


def _summary(report: dict) -> dict[str, dict[str, float]]:
    """Recall@1 per query set per descriptor (and SNR), from a protocol report."""
    out: dict[str, dict[str, float]] = {}
    for label, entry in report["descriptors"].items():
        row = {name: r["recall_at_1"] for name, r in entry["sets"].items()}
        row.update({f"{name}_queries": r["queries"] for name, r in entry["sets"].items()})
        if "snr" in entry:
            snr = entry["snr"]
            row["snr"] = snr.get("snr") if isinstance(snr, dict) else snr
        out[label] = row
    return out


def evaluate_models(
    recipe: dict, paths: dict[str, Path], *, log: Callable[[str], None] = LOG.info, with_untrained: bool = True
) -> dict[str, Any]:
    """Run the recipe's `evaluation` section; returns {"sim": {drive: summary}, "kitti": summary, ...}."""
    # evaluation imports the simulator (trimesh, networkx: seconds), which training on recorded data never needs
    from spherevlad_ros.evaluation.protocol import ProtocolConfig, run_protocol, strip_private
    from spherevlad_ros.evaluation.sources import datasets_source, sim_source

    ev = recipe["evaluation"]
    cache = ev.get("cache_dir", "cache/eval")
    set_torch_threads(int(ev["threads"]) if ev.get("threads") else None)
    descriptors = _descriptors(paths)
    if with_untrained:
        tmp = Path(recipe["output"].get("checkpoint_dir") or "runs") / "untrained_spherevlad++.pt"
        export_untrained_model(tmp, "spherevlad++", seed=int(recipe["seed"]))
        descriptors["untrained spherevlad++"] = SphereVladDescriptor(str(tmp), device="cpu")
    result: dict[str, Any] = {"sim": {}, "reports": {}}
    sim_cfg = ProtocolConfig(**merge({"sets": ["sweep", "revisits"]}, ev.get("sim_protocol", {})))
    for spec in ev.get("sim", []):
        t0 = time.time()
        src = sim_source(**spec)
        report = run_protocol(descriptors, src.frames, sim_cfg, cache_dir=cache, fingerprint=eval_fingerprint(spec),
                              renderer_factory=src.renderer_factory, progress=False)  # fmt: skip
        key = f"{spec.get('preset')}/{spec.get('sensor')}/seed{spec.get('seed')}"
        result["sim"][key] = _summary(report)
        result["reports"][key] = strip_private(report)
        log(f"evaluation {key} ({time.time() - t0:.0f} s): {result['sim'][key]}")
    kitti = ev.get("kitti")
    if kitti and Path(kitti["root"]).is_dir():
        repeats = int(kitti.get("repeats", 1))
        for label, seqs in (("kitti_heldout", kitti.get("sequences", [])), ("kitti_all", kitti.get("all", []))):
            if not seqs:
                continue
            t0 = time.time()
            ds = [KittiDataset(kitti["root"], s) for s in seqs]
            src = datasets_source(ds, {"kind": "kitti", "sequences": list(seqs)})
            # a few database submaps per sequence: the perturbed queries are drawn `repeats` times (new seeds)
            runs = []
            for rep in range(repeats):
                cfg = ProtocolConfig(**merge({"sets": ["perturbed"], "seed": rep}, ev.get("kitti_protocol", {})))
                report = run_protocol(descriptors, src.frames, cfg, cache_dir=cache, fingerprint=src.fingerprint,
                                      progress=False)  # fmt: skip
                runs.append(_summary(report))
            result[label] = _pool(runs)
            result["reports"][label] = strip_private(report)
            log(f"evaluation {label} x{repeats} ({time.time() - t0:.0f} s): {result[label]}")
    elif kitti:
        result["kitti_heldout"] = "skipped: KITTI root absent"
    result["mean_over_sim"] = _mean_over_drives(result["sim"])
    return result


def _pool(runs: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Query-weighted Recall@1 over repeated runs of the same query sets (query counts summed)."""
    out: dict[str, dict[str, float]] = {}
    for label in runs[0]:
        row: dict[str, float] = {}
        for key in runs[0][label]:
            if key.endswith("_queries") or key == "snr":
                continue
            n = np.array([r[label].get(f"{key}_queries", 0) for r in runs], float)
            v = np.array([r[label][key] for r in runs], float)
            row[key] = float((v * n).sum() / n.sum()) if n.sum() else float("nan")
            row[f"{key}_queries"] = int(n.sum())
        out[label] = row
    return out


def _mean_over_drives(sim: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Per descriptor, the mean over drives of each Recall@1 figure."""
    out: dict[str, dict[str, float]] = {}
    for summary in sim.values():
        for label, row in summary.items():
            for k, v in row.items():
                if isinstance(v, (int, float)) and not k.endswith("_queries") and np.isfinite(v):
                    out.setdefault(label, {}).setdefault(k, []).append(float(v))  # type: ignore[arg-type]
    return {label: {k: float(np.mean(v)) for k, v in row.items()} for label, row in out.items()}


def _pct(v: Any) -> str:
    return "n/a" if not isinstance(v, (int, float)) or not np.isfinite(v) else f"{100 * v:.1f}"


def _held_out_rows(sim: dict[str, Any], labels: list[str]) -> list[str]:
    """Rows of a `sim_heldout` section: {drive: {set: {descriptor: {"queries", "recall_at_1"}}}}."""
    lines = []
    for drive, sets in sim.items():
        for name in sorted(sets, key=lambda k: (not k.startswith("revisits"), k)):
            row = [_pct(sets[name].get(lab, {}).get("recall_at_1")) for lab in labels]
            n = next(iter(sets[name].values()), {}).get("queries", "")
            lines.append(f"| {drive} | {name} | " + " | ".join(row) + f" | {n} |")
    return lines


def markdown_tables(metrics: dict[str, Any]) -> str:
    """The model card's tables (Recall@1 in %) from the metrics of `evaluate_models` (or a `sim_heldout` section)."""
    labels = ["spherevlad++", "spherevlad", "scancontext", "untrained spherevlad++"]
    if "sim_heldout" in metrics:
        labels[-1] = "histogram"
    lines = ["| drive | set | " + " | ".join(labels) + " | queries |", "|---|---|" + "---|" * (len(labels) + 1)]
    lines += _held_out_rows(metrics.get("sim_heldout", {}), labels)
    for drive, summary in metrics.get("sim", {}).items():
        sets = [k for k in next(iter(summary.values())) if not k.endswith("_queries") and k != "snr"]
        for name in sorted(sets, key=lambda k: (not k.startswith("revisits"), k)):
            row = [_pct(summary.get(lab, {}).get(name)) for lab in labels]
            n = next(iter(summary.values())).get(f"{name}_queries", "")
            lines.append(f"| {drive} | {name} | " + " | ".join(row) + f" | {n} |")
    mean = metrics.get("mean_over_sim", {})
    if mean:
        for name in ("revisits_same", "revisits_reverse", "sweep_0", "sweep_180"):
            row = [_pct(mean.get(lab, {}).get(name)) for lab in labels]
            lines.append(f"| mean of drives | {name} | " + " | ".join(row) + " | |")
    for key in ("kitti_heldout", "kitti_all"):
        summary = metrics.get(key)
        if isinstance(summary, dict):
            row = [_pct(summary.get(lab, {}).get("perturbed")) for lab in labels]
            n = summary.get("spherevlad++", {}).get("perturbed_queries", "")
            lines.append(f"| {key} | random yaw, +-2 m | " + " | ".join(row) + f" | {n} |")
    snr = {lab: mean.get(lab, {}).get("snr") for lab in labels if "snr" in mean.get(lab, {})}
    if snr:
        lines.append("")
        lines.append("SNR (mean over drives): " + ", ".join(f"{k} {v:.3f}" for k, v in snr.items()))
    return "\n".join(lines)


if __name__ == "__main__":  # print the tables of a shipped model's metrics JSON
    import json
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m spherevlad_ros.training.report spherevlad_ros/models/<name>.json")
    try:
        metrics = json.loads(Path(sys.argv[1]).read_text())["metrics"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        sys.exit(f"error: {sys.argv[1]} is not a model metrics JSON with a 'metrics' section: {exc}")
    print(markdown_tables(metrics))
