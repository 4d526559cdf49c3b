"""`spherevlad train`, `spherevlad export` and `spherevlad train-default` (the `make model` recipe)."""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

import yaml

from spherevlad_ros.errors import SphereVladError
from spherevlad_ros.model import ProjectionConfig, build_model, export_model
from spherevlad_ros.model.ring_key import RingSpectrum
from spherevlad_ros.training.default_model import train_default
from spherevlad_ros.training.recipe import load_recipe
from spherevlad_ros.training.run import export_shipped, load_data, train_model, training_metadata
from spherevlad_ros.training.trainer import load_checkpoint

LOG = logging.getLogger("spherevlad.train")


def _log(msg: str) -> None:
    print(msg, flush=True)


def _overrides(args: argparse.Namespace) -> dict:
    out: dict = {}
    if getattr(args, "max_time", None) is not None:
        out["max_time_s"] = float(args.max_time)
    if getattr(args, "max_steps", None) is not None:
        out["max_steps"] = int(args.max_steps)
    if getattr(args, "device", None):
        out["device"] = args.device
    return out


def cmd_train(args: argparse.Namespace) -> int:
    """Train one network on a config's data and export it as a TorchScript model file."""

    recipe = load_recipe(args.config)
    data = load_data(recipe, "data", log=_log)
    if data is None:
        print(f"error: {args.config} yields no training submaps", file=sys.stderr)
        return 2
    val = load_data(recipe, "validation", log=_log) if recipe.get("validation") else None
    net, record = train_model(
        args.model, recipe, data, val, resume=not args.restart, log=_log, overrides=_overrides(args)
    )
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 writes the model file
        return 0
    output = Path(args.output or f"runs/{args.model}.pt")
    command = (
        "spherevlad train " + " ".join(sys.argv[2:])
        if len(sys.argv) > 2
        else f"spherevlad train --config {args.config}"
    )
    # as the recipe's `export` section ships it, so the file is the descriptor that `train-default` would ship
    meta = export_shipped(net, output, args.model, recipe, training_metadata(recipe, data, record, command))
    _log(f"wrote {output} (weights {meta['weights_sha256'][:12]})")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export a training checkpoint (last.pt) as a TorchScript model file with metadata."""

    state = load_checkpoint(args.checkpoint, bare_state_dict=True)
    projection = ProjectionConfig(
        bandwidth=args.bandwidth,
        radius=args.radius,
        voxel=args.voxel,
        subcolumns=args.subcolumns,
        canonical_yaw=args.canonical_yaw,
        signal=args.signal,
        height_offset=args.height_offset,
    )
    spectrum = None
    if args.ring_spectrum_weight:
        spectrum = RingSpectrum(args.ring_spectrum_weight, args.ring_spectrum_rings, args.ring_spectrum_harmonics)
    net = build_model(args.model, projection.bandwidth, variant=args.variant)
    try:
        missing, unexpected = net.load_state_dict(state["model"], strict=False)
    except RuntimeError as exc:  # a tensor of another shape
        raise ValueError(f"{args.checkpoint} does not hold {args.model} weights (other tensor shapes)") from exc
    if missing or unexpected:
        raise ValueError(
            f"{args.checkpoint} does not hold {args.model} weights: missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    training = {
        "command": f"spherevlad export --checkpoint {args.checkpoint} --model {args.model} --variant {args.variant}"
        + (f" --ring-key-weight {args.ring_key_weight:g}" if args.ring_key_weight else "")
        + (
            f" --ring-spectrum-weight {args.ring_spectrum_weight:g} --ring-spectrum-rings {args.ring_spectrum_rings}"
            f" --ring-spectrum-harmonics {args.ring_spectrum_harmonics}"
            if args.ring_spectrum_weight
            else ""
        ),
        "checkpoint": str(args.checkpoint),
        "steps": int(state.get("step", 0)),
        "config": state.get("config", {}),
    }
    meta = export_model(
        net.eval(),
        args.output,
        name=args.model,
        projection=projection,
        training=training,
        ring_key_weight=args.ring_key_weight,
        ring_spectrum=spectrum,
    )
    _log(f"wrote {args.output} (weights {meta['weights_sha256'][:12]})")
    return 0


def cmd_train_default(args: argparse.Namespace) -> int:
    """Train, evaluate and ship the default models described by the committed recipe."""

    summary = train_default(
        args.config,
        models=args.models,
        resume=not args.restart,
        log=_log,
        overrides=_overrides(args),
        evaluate=not args.no_eval,
        train=not args.eval_only,
    )
    _log(json.dumps(summary, indent=2))
    return 0


def _one_line_errors(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Bad recipes, data and checkpoints end the command with one line on stderr and exit code 2."""

    @functools.wraps(command)
    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except (SphereVladError, ValueError, OSError, yaml.YAMLError) as exc:
            print(f"spherevlad {args.command}: {exc}".splitlines()[0], file=sys.stderr)
            return 2

    return run


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the train, export and train-default subcommands."""
    p = subparsers.add_parser("train", help="train SphereVLAD(++) on the data of a config file")
    p.add_argument("--config", required=True, help="YAML recipe (see config/default_model.yaml)")
    p.add_argument("--model", default="spherevlad++", choices=["spherevlad++", "spherevlad"])
    p.add_argument("--output", help="model file to write (default runs/<model>.pt)")
    p.add_argument("--max-time", type=float, help="training time budget in seconds")
    p.add_argument("--max-steps", type=int, help="stop after this many optimiser steps")
    p.add_argument("--device", help="auto (default), cpu, cuda, cuda:N")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint instead of resuming")
    p.set_defaults(func=_one_line_errors(cmd_train))

    e = subparsers.add_parser("export", help="export a training checkpoint as a TorchScript model file")
    e.add_argument("--checkpoint", required=True, help="checkpoint written by training (last.pt)")
    e.add_argument("--model", default="spherevlad++", choices=["spherevlad++", "spherevlad"])
    e.add_argument("--output", required=True, help="model file to write")
    e.add_argument("--bandwidth", type=int, default=32)
    e.add_argument("--radius", type=float, default=50.0)
    e.add_argument("--voxel", type=float, default=0.0, help="voxel the model snaps input points to (m; 0: none)")
    e.add_argument("--subcolumns", type=int, default=4, help="azimuth slices per panorama pixel (1: official)")
    e.add_argument(
        "--canonical-yaw",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="turn each cloud by the phase of its azimuthal harmonic first (model/projection.py; default on)",
    )
    e.add_argument(
        "--signal",
        default="range",
        choices=["range", "height"],
        help="what a pixel holds: the nearest range (official) or the highest point of a polar cell",
    )
    e.add_argument(
        "--height-offset", type=float, default=2.0, help="height signal: metres below the sensor where a pixel is 0"
    )
    e.add_argument(
        "--variant", default="invariant", choices=["invariant", "official"], help="network variant (default invariant)"
    )
    e.add_argument(
        "--ring-key-weight",
        type=float,
        default=0.0,
        help="append the panorama's ring key at this weight to the descriptor (model/model_file.py; 0: none)",
    )
    e.add_argument(
        "--ring-spectrum-weight",
        type=float,
        default=0.0,
        help="append the panorama's ring spectrum at this weight (model/ring_key.py; 0: none)",
    )
    e.add_argument("--ring-spectrum-rings", type=int, default=16, help="ring spectrum: coarse rings (divide 2b)")
    e.add_argument("--ring-spectrum-harmonics", type=int, default=8, help="ring spectrum: harmonics 1..K per ring")
    e.set_defaults(func=_one_line_errors(cmd_export))

    d = subparsers.add_parser("train-default", help="train, evaluate and ship the default models (make model)")
    d.add_argument("--config", default="config/default_model.yaml")
    d.add_argument("--models", nargs="+", choices=["spherevlad++", "spherevlad"], help="default: the recipe's")
    d.add_argument("--max-time", type=float, help="override the per-model training time budget (s)")
    d.add_argument("--max-steps", type=int)
    d.add_argument("--device")
    d.add_argument("--restart", action="store_true", help="ignore existing checkpoints")
    d.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation")
    d.add_argument("--eval-only", action="store_true", help="evaluate the model files already written")
    d.set_defaults(func=_one_line_errors(cmd_train_default))
