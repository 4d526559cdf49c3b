"""`make model`: train SphereVLAD++ and SphereVLAD from the committed recipe, evaluate them, ship them.

Writes `<output.dir>/<name>.pt` (TorchScript + metadata: recipe, data used, training record, metrics) and
`<output.dir>/<name>.json` (the same metrics, readable without torch). Training resumes from the
checkpoints in `output.checkpoint_dir`, so an interrupted `make model` continues where it stopped.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from spherevlad_ros.core.jsonsafe import json_safe
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.model.model_file import load_model
from spherevlad_ros.model.network import build_model
from spherevlad_ros.training.recipe import load_recipe
from spherevlad_ros.training.report import evaluate_models
from spherevlad_ros.training.run import export_of, export_shipped, load_data, train_model, training_metadata

LOG = logging.getLogger(__name__)


def write_json(path: Path, obj: dict) -> None:
    """Atomic JSON write."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(json_safe(obj), f, indent=2, sort_keys=True)
    os.chmod(tmp, 0o644)  # shipped with the package: readable by everyone, like the rest of it
    os.replace(tmp, path)


def train_default(
    config: str | Path,
    *,
    models: list[str] | None = None,
    resume: bool = True,
    log: Callable[[str], None] = LOG.info,
    overrides: dict | None = None,
    evaluate: bool = True,
    train: bool = True,
) -> dict:
    """Run the recipe for each model (train=False: evaluate the files already there); {name: {...}}."""
    recipe = load_recipe(config)
    threads = recipe["train"].get("threads")
    set_torch_threads(int(threads) if threads else None)
    out_dir = Path(recipe["output"]["dir"])
    names = models or recipe["models"]
    command = f"spherevlad train-default --config {config}"
    summary: dict = {name: {"path": str(out_dir / f"{name}.pt")} for name in names}
    if train:
        t0 = time.time()
        data = load_data(recipe, "data", log=log)
        if data is None:
            raise ValueError(f"{config}: the recipe yields no training submaps")
        val = load_data(recipe, "validation", log=log)
        n_val = 0 if val is None else len(val)
        log(f"data: {len(data)} training submaps, {n_val} validation ({time.time() - t0:.0f} s)")
        for name in names:
            net, record = train_model(name, recipe, data, val, resume=resume, log=log, overrides=overrides)
            export_shipped(net, summary[name]["path"], name, recipe, training_metadata(recipe, data, record, command))
            os.chmod(summary[name]["path"], 0o644)
            log(f"{name}: wrote {summary[name]['path']}")
    if evaluate and recipe.get("evaluation"):
        metrics = evaluate_models(recipe, {n: Path(s["path"]) for n, s in summary.items()}, log=log)
        reports = metrics.pop("reports", {})
        write_json(out_dir / "evaluation_reports.json", reports)
        for name, s in summary.items():
            loaded = load_model(s["path"], device="cpu")
            training = dict(loaded.metadata["training"])
            training["metrics"] = metrics
            _reexport(loaded, Path(s["path"]), name, recipe, training)
            s["metrics"] = metrics
    for name, s in summary.items():
        meta = load_model(s["path"], device="cpu").metadata
        s["record"] = meta["training"].get("record", {})
        metrics = meta["training"].get("metrics", {})
        card = {"model": name, "weights_sha256": meta["weights_sha256"], "record": s["record"], "metrics": metrics}
        write_json(out_dir / f"{name}.json", card)
    return summary


def _reexport(loaded, path: Path, name: str, recipe: dict, training: dict) -> None:
    """Re-export the weights of a loaded model file with new training metadata (same weights, same sha256)."""
    projection, variant = export_of(recipe, name)
    net = build_model(name, projection.bandwidth, variant=variant)
    scripted = loaded.module.state_dict()
    net.load_state_dict({k: scripted[f"net.{k}"] for k in net.state_dict()})
    export_shipped(net, path, name, recipe, training)
    os.chmod(path, 0o644)
