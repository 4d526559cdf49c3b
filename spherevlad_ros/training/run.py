"""Train a SphereVLAD(++) network from a recipe and export it: what `spherevlad train` and `train-default` run."""

from __future__ import annotations

import copy
import logging
import platform
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from spherevlad_ros.core.jsonsafe import json_safe
from spherevlad_ros.model.model_file import export_model
from spherevlad_ros.model.network import build_model
from spherevlad_ros.model.projection import ProjectionConfig
from spherevlad_ros.model.ring_key import RingSpectrum
from spherevlad_ros.training.augment import AugmentConfig, Augmenter
from spherevlad_ros.training.recipe import TrainingData, collect_sources, merge
from spherevlad_ros.training.trainer import TrainConfig, Trainer, TupleDataset
from spherevlad_ros.training.tuples import TupleConfig, TupleMiner
from spherevlad_ros.training.validate import encode, revisit_recall

LOG = logging.getLogger(__name__)


def projection_of(recipe: dict) -> ProjectionConfig:
    return ProjectionConfig(**recipe["projection"])


def export_of(recipe: dict, name: str) -> tuple[ProjectionConfig, str]:
    """The projection and network variant a recipe ships `name` with: its `export` section over the training
    projection and the last stage's variant (the network's weights do not depend on either)."""
    section = recipe.get("export", {})
    projection = ProjectionConfig(**{**recipe["projection"], **section.get("projection", {})})
    return projection, str(section.get("variant", variant_of(recipe, name)))


def ring_key_weight_of(recipe: dict, name: str) -> float:
    """The ring key weight a recipe ships `name` with (`export.ring_key_weight`: a number for every model, or
    {model name: number}; 0, the default, ships the network's descriptor alone)."""
    value = recipe.get("export", {}).get("ring_key_weight", 0.0)
    if isinstance(value, dict):
        value = value.get(name, 0.0)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"export.ring_key_weight should be a number or {{model: number}}, got {value!r}")
    return float(value)


def ring_spectrum_of(recipe: dict, name: str) -> RingSpectrum | None:
    """The ring spectrum a recipe ships `name` with (`export.ring_spectrum`: {weight, rings, harmonics} for every
    model, or {model name: {...}}; absent, the default, ships none)."""
    value = recipe.get("export", {}).get("ring_spectrum")
    if isinstance(value, dict) and not value.keys() & {"weight", "rings", "harmonics"}:
        value = value.get(name)
    return None if value is None else RingSpectrum.from_dict(value)


def export_shipped(net: torch.nn.Module, path: str | Path, name: str, recipe: dict, training: dict) -> dict:
    """Export `net`'s weights as the recipe ships `name` (its `export` section: projection, variant, ring key and
    ring spectrum) with `training` metadata; the weights do not depend on the variant. Returns the metadata."""
    projection, variant = export_of(recipe, name)
    shipped = build_model(name, projection.bandwidth, variant=variant)
    shipped.load_state_dict(net.state_dict())
    return export_model(
        shipped.eval(),
        path,
        name=name,
        projection=projection,
        training=training,
        ring_key_weight=ring_key_weight_of(recipe, name),
        ring_spectrum=ring_spectrum_of(recipe, name),
    )


def variant_of(recipe: dict, name: str | None = None) -> str:
    """The network variant a recipe ships for `name`: its last fine-tuning stage's, else the recipe's (default
    "official")."""
    variant = str(recipe.get("network", {}).get("variant", "official"))
    stages = recipe.get("finetune", {}).get(name) if name else None
    if isinstance(stages, dict):
        stages = [stages]
    for stage in stages or []:
        variant = str(stage.get("variant", variant))
    return variant


def load_data(recipe: dict, key: str = "data", log: Callable[[str], None] = LOG.info) -> TrainingData | None:
    """Stacked panoramas of a recipe section (None when the section yields no submap)."""
    sources = collect_sources(recipe, key, log=log)
    if not any(s.submaps for s in sources):
        return None
    max_points = int(recipe["data"].get("reproject_max_points", 20000))
    return TrainingData.from_sources(sources, projection_of(recipe), max_points, seed=int(recipe["seed"]))


def validation_recall(model: torch.nn.Module, val: TrainingData | None) -> dict[str, float]:
    """Revisit Recall@1 of `model` on the held-out validation data ({} without it)."""
    if val is None:
        return {}
    desc = encode(model, val.panoramas)
    return revisit_recall(desc, val.positions, val.yaws, val.distances, val.groups)


def train_model(
    name: str,
    recipe: dict,
    data: TrainingData,
    val: TrainingData | None = None,
    *,
    resume: bool = True,
    log: Callable[[str], None] = LOG.info,
    overrides: dict | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Train network `name` on `data`; returns the trained network (CPU, eval mode) and its training record.

    With a `finetune.<name>` section in the recipe (one stage, or a list of them), the network trained by the
    main stage (which resumes, so a finished one takes no step) is then fine-tuned stage after stage: each with a
    fresh optimiser and learning-rate schedule, initialised from the previous stage's last checkpoint, with its
    own `train` and `augment` settings over the recipe's, its own `augment_schedule` (none by default), network
    `variant` (default: the recipe's) and checkpoint folder (`checkpoint`, default `<name>-finetune` for the
    first, `<name>-finetune<k>` after). A stage's `recipe` section (e.g. its own `data`, `submap`,
    `projection`, `validation`) is merged over the recipe for that stage and the ones after it, which then
    train on data loaded for it. The record is the last stage's, with the earlier ones under `stages`.
    """
    seed = int(recipe["seed"])
    train_cfg = merge(recipe["train"], recipe.get("train_per_model", {}).get(name, {}))
    ckpt_root = recipe["output"].get("checkpoint_dir")
    source = train_cfg.pop("init_from_model", None)
    if source:  # start from another model's trained weights, e.g. SphereVLAD++ from SphereVLAD's
        if not ckpt_root:
            raise ValueError("init_from_model needs output.checkpoint_dir (it starts from that model's checkpoint)")
        train_cfg["init_from"] = str(Path(ckpt_root) / str(source) / "last.pt")
    finetune = recipe.get("finetune", {}).get(name) or []
    stages = [finetune] if isinstance(finetune, dict) else list(finetune)
    if not stages:
        train_cfg = merge(train_cfg, overrides or {})
    train_cfg.setdefault("checkpoint_dir", str(Path(ckpt_root) / name) if ckpt_root else None)
    per_model = recipe.get("augment_per_model", {}).get(name, {})
    schedule = per_model.get("schedule", recipe.get("augment_schedule", []))
    augment = merge(recipe["augment"], {k: v for k, v in per_model.items() if k != "schedule"})
    variant = variant_of(recipe)
    net, record = _train_stage(name, recipe, data, val, train_cfg, augment, schedule, resume, log, seed, variant)
    if not stages:
        return net, record
    if train_cfg["checkpoint_dir"] is None:
        raise ValueError("a finetune stage needs output.checkpoint_dir (it starts from the main stage's checkpoint)")
    done = [{"stage": "main", "variant": variant, **{k: v for k, v in record.items() if k != "validation_curve"}}]
    previous = train_cfg
    for k, stage in enumerate(stages):
        ft_cfg = merge(previous, stage.get("train", {}))
        if k == len(stages) - 1:
            ft_cfg = merge(ft_cfg, overrides or {})
        folder = stage.get("checkpoint", f"{name}-finetune" + (str(k + 1) if k else ""))
        ft_cfg["checkpoint_dir"] = str(Path(ckpt_root) / folder)
        ft_cfg["init_from"] = str(Path(previous["checkpoint_dir"]) / "last.pt")
        if stage.get("recipe"):
            recipe = merge(recipe, stage["recipe"])
            data, val = _stage_data(recipe, log)
        augment = merge(recipe["augment"], stage.get("augment", {}))
        variant = str(stage.get("variant", variant))
        log(f"{name}: fine-tuning stage {k + 1} ({variant}) from {ft_cfg['init_from']}")
        net, record = _train_stage(
            name, recipe, data, val, ft_cfg, augment, stage.get("augment_schedule", []), resume, log, seed, variant
        )
        record["data"] = {"sources": data.sources, "submaps": len(data), "fingerprint": data.fingerprint()}
        if k < len(stages) - 1:
            done.append(
                {"stage": folder, "variant": variant, **{a: b for a, b in record.items() if a != "validation_curve"}}
            )
        previous = ft_cfg
    record["stages"] = done
    record["variant"] = variant
    return net, record


def _stage_data(recipe: dict, log: Callable[[str], None]) -> tuple[TrainingData, TrainingData | None]:
    """Training and validation data of a stage with its own recipe section."""
    data = load_data(recipe, "data", log=log)
    if data is None:
        raise ValueError("a fine-tuning stage's recipe yields no training submaps")
    return data, load_data(recipe, "validation", log=log) if recipe.get("validation") else None


def _train_stage(
    name: str,
    recipe: dict,
    data: TrainingData,
    val: TrainingData | None,
    train_cfg: dict,
    augment: dict,
    schedule: list,
    resume: bool,
    log: Callable[[str], None],
    seed: int,
    variant: str = "official",
) -> tuple[torch.nn.Module, dict]:
    """One training run (resuming from its checkpoint folder); the network (CPU, eval mode) and its record."""
    config = TrainConfig(**{**train_cfg, "seed": seed})
    projection = projection_of(recipe)
    torch.manual_seed(seed)
    net = build_model(name, projection.bandwidth, variant=variant)
    miner = TupleMiner(data.positions, data.groups, TupleConfig(**recipe["tuples"]), data.real)
    augmenter = Augmenter(AugmentConfig(**augment, projection=projection))
    views = config.consistency_weight > 0.0
    lazy = config.mining == "cached"
    dataset = TupleDataset(data.panoramas, miner, augmenter, data.point_getter(), seed=seed, views=views, lazy=lazy)
    trainer = Trainer(net, dataset, config)
    resumed = trainer.resume() if resume else trainer._init_weights()
    schedule = sorted(schedule, key=lambda e: e["step"])

    def apply_schedule(step: int) -> None:
        """Augmentation for the next step: the stage's `augment`, updated by every schedule entry reached."""
        settings = dict(augment)
        for entry in schedule:
            if step >= entry["step"]:
                settings.update({k: v for k, v in entry.items() if k != "step"})
        new = AugmentConfig(**settings, projection=projection)
        if new != augmenter.config:
            log(f"{name}: step {step}: augmentation {settings}")
            augmenter.config = new

    apply_schedule(trainer.step)
    before = validation_recall(trainer.module, val) if not resumed else {}
    if before:
        log(f"{name}: validation recall before training {before}")
    curve: list[dict] = []
    every = int(recipe.get("validation", {}).get("every", 0) or 0)

    def on_step(t: Trainer, loss: float) -> None:
        apply_schedule(t.step)
        if t.rank == 0 and config.log_every and t.step % config.log_every == 0:
            recent = np.mean([h["loss"] for h in t.history[-config.log_every :]])
            log(f"{name}: step {t.step} epoch {t.epoch} loss {recent:.4f} ({t.train_seconds:.0f} s)")
        if every and t.step % every == 0 and val is not None:
            r = validation_recall(t.module, val)
            curve.append({"step": t.step, "seconds": round(t.train_seconds, 1), **r})
            log(f"{name}: step {t.step} validation {r}")

    start = time.time()
    trainer.train(on_step)
    after = validation_recall(trainer.module, val)
    log(f"{name}: trained {trainer.step} steps, {trainer.tuples_seen} tuples, {trainer.train_seconds:.0f} s; {after}")
    validation = {"validation_untrained": before, "validation_trained": after, "validation_curve": curve}
    record = _stage_record(name, config, trainer, len(dataset), time.time() - start, validation)
    return trainer.module.to("cpu").eval(), record


def _stage_record(
    name: str, config: TrainConfig, trainer: Trainer, anchors: int, wall_s: float, validation: dict
) -> dict:
    """The training record of one stage (JSON-safe): settings, progress, first and last loss, validation."""
    losses = [h["loss"] for h in trainer.history]
    k = max(1, min(50, len(losses) // 5))
    record = {
        "model": name,
        "config": {k2: v for k2, v in asdict(config).items() if k2 not in ("checkpoint_dir",)},
        "steps": trainer.step,
        "epochs_completed": trainer.epoch,
        "tuples_seen": trainer.tuples_seen,
        "anchors": anchors,
        "train_seconds": round(trainer.train_seconds, 1),
        "wall_seconds_this_run": round(wall_s, 1),
        "loss_first": float(np.mean(losses[:k])) if losses else None,
        "loss_last": float(np.mean(losses[-k:])) if losses else None,
        **validation,
        "device": str(trainer.device),
        "threads": torch.get_num_threads(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
    }
    return json_safe(record)


def training_metadata(recipe: dict, data: TrainingData, record: dict, command: str) -> dict:
    """The `training` block of a model file's metadata: command, recipe, data actually used, training record."""
    recipe = copy.deepcopy(recipe)
    return json_safe(
        {
            "command": command,
            "recipe": recipe,
            "data": data.sources,
            "data_submaps": len(data),
            "data_fingerprint": data.fingerprint(),
            "uses_kitti": any(s["kind"] == "kitti" for s in data.sources),
            "record": record,
            "torch": torch.__version__,
        }
    )
