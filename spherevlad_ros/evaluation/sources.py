"""Where an evaluation's frames come from: a simulated drive, or one or more datasets, behind one shape.

A `DriveSource` gives the frames lazily (so a submap-cache hit simulates or reads nothing), a fingerprint
for the cache, and, for simulated drives, the renderer that query_source "render" needs.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spherevlad_ros.errors import ConfigError
from spherevlad_ros.evaluation.protocol import Renderer
from spherevlad_ros.sim.simulation import code_fingerprint, simulate_drive

SEPARATION_M = 10000.0
"""Sequences evaluated together are moved this far apart (x) so their places never coincide."""


@dataclass
class DriveSource:
    """Frames of one evaluation drive plus what the protocol needs to know about them."""

    description: dict[str, Any]
    frames: Callable[[], Iterable[Any]]
    fingerprint: str
    renderer_factory: Callable[[], Renderer] | None = None
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)


def sim_source(
    preset: str = "urban",
    sensor: str = "hdl64",
    seed: int = 1000,
    length: float = 500.0,
    revisit: str = "both",
    scan_spacing: float | None = 1.0,
    render_scans: int = 5,
) -> DriveSource:
    """A simulated drive (spherevlad_ros.sim), simulated only when its frames are first needed."""
    args = {
        "preset": preset,
        "sensor": sensor,
        "seed": int(seed),
        "length": float(length),
        "revisit": revisit,
        "scan_spacing": scan_spacing,
    }
    fingerprint = hashlib.sha256(
        json.dumps({"sim": args, "code": code_fingerprint()}, sort_keys=True).encode()
    ).hexdigest()
    source = DriveSource({"kind": "sim", **args}, lambda: [], fingerprint)

    def drive() -> Any:
        if "drive" not in source._cache:
            source._cache["drive"] = simulate_drive(
                preset, sensor, int(seed), float(length), revisit, scan_spacing=scan_spacing
            )
        return source._cache["drive"]

    def renderer() -> Renderer:
        d = drive()
        return Renderer(d.world, d.sensor, {float(f.stamp): f.pose for f in d.frames}, scans=render_scans, seed=seed)

    source.frames = lambda: drive().frames
    source.renderer_factory = renderer
    return source


def _separated(datasets: Sequence[Any]) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """Frames of several datasets, each moved SEPARATION_M further along x and 1e6 s later."""
    for k, ds in enumerate(datasets):
        for f in ds:
            pose = np.array(f.pose, dtype=np.float64)
            pose[0, 3] += SEPARATION_M * k
            yield float(f.stamp) + 1.0e6 * k, f.points, pose


def datasets_source(datasets: Sequence[Any], description: dict[str, Any]) -> DriveSource:
    """One or more datasets (KittiDataset, FolderDataset, BagDataset) evaluated as one database."""
    if not datasets:
        raise ConfigError("no dataset to evaluate")
    h = hashlib.sha256()
    for ds in datasets:
        fp = getattr(ds, "fingerprint", None)
        h.update((fp() if callable(fp) else repr(ds)).encode())
    if len(datasets) == 1:
        return DriveSource(description, lambda: datasets[0], h.hexdigest())
    return DriveSource(description, lambda: _separated(datasets), h.hexdigest())
