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

from spherevlad_ros.training.recipe import load_recipe
from spherevlad_ros.training.run import _json_safe, load_data, projection_of, train_model, training_metadata

LOG = logging.getLogger(__name__)


def write_json(path: Path, obj: dict) -> None:
    """Atomic JSON write."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(_json_safe(obj), f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def train_default(
    config: str | Path,
    *,
    models: list[str] | None = None,
    resume: bool = True,
    log: Callable[[str], None] = LOG.info,
    overrides: dict | None = None,
    evaluate: bool = True,
) -> dict:
    """Run the recipe for each model; returns {name: {"path", "record", "metrics"}}."""
    import torch

    from spherevlad_ros.model import export_model

    recipe = load_recipe(config)
    threads = recipe["train"].get("threads")
    if threads:
        torch.set_num_threads(int(threads))
    t0 = time.time()
    data = load_data(recipe, "data", log=log)
    if data is None:
        raise ValueError(f"{config}: the recipe yields no training submaps")
    val = load_data(recipe, "validation", log=log)
    log(f"data: {len(data)} training submaps, {0 if val is None else len(val)} validation ({time.time() - t0:.0f} s)")
    out_dir = Path(recipe["output"]["dir"])
    command = f"spherevlad train-default --config {config}"
    summary: dict = {}
    for name in models or recipe["models"]:
        net, record = train_model(name, recipe, data, val, resume=resume, log=log, overrides=overrides)
        path = out_dir / f"{name}.pt"
        training = training_metadata(recipe, data, record, command)
        export_model(net, path, name=name, projection=projection_of(recipe), training=training)
        log(f"{name}: wrote {path}")
        summary[name] = {"path": str(path), "record": record}
    if evaluate and recipe.get("evaluation"):
        from spherevlad_ros.training.report import evaluate_models

        metrics = evaluate_models(recipe, {n: Path(s["path"]) for n, s in summary.items()}, log=log)
        for name, s in summary.items():
            s["metrics"] = metrics.get(name, {})
        for name, s in summary.items():
            # re-export with the metrics inside the metadata (same weights, so the same weights_sha256)
            net_meta = training_metadata(recipe, data, s["record"], command)
            net_meta["metrics"] = s["metrics"]
            net_meta["metrics_all_models"] = metrics
            from spherevlad_ros.model import load_model

            loaded = load_model(s["path"], device="cpu")
            _reexport(loaded, Path(s["path"]), name, recipe, net_meta)
    for name, s in summary.items():
        write_json(out_dir / f"{name}.json", {"model": name, "record": s["record"], "metrics": s.get("metrics", {})})
    return summary


def _reexport(loaded, path: Path, name: str, recipe: dict, training: dict) -> None:
    """Re-export the weights of a loaded model file with new training metadata."""
    from spherevlad_ros.model import build_model, export_model

    net = build_model(name, projection_of(recipe).bandwidth)
    state = {k.removeprefix("net."): v for k, v in loaded.module.state_dict().items() if k.startswith("net.")}
    net.load_state_dict(state)
    export_model(net.eval(), path, name=name, projection=projection_of(recipe), training=training)
