"""The default-model data recipe: simulated drives (several presets and sensors) plus the real KITTI scans.

`collect_submaps` turns a recipe's data section into submaps (cached on disk, see `submaps.SubmapCache`);
`TrainingData.from_sources` stacks their panoramas once (the projection is fixed, so it is computed once per
submap; yaw augmentation then rolls columns) and keeps a bounded subset of every submap's points for the
occasional continuous-yaw / translation re-projection.

`data.extra_windows` (metres) cuts every simulated drive again with those windows at the same key poses, and
`data.half_windows` ("ahead", "behind") with only the scans on that side of each key pose, so training sees places
from fewer scans too, as a drive's first and last submaps are.

`data.rendered_views` ({views, max_translation, scans}) adds, per simulated submap, `views` submaps whose scans the
simulator ray casts again from poses moved by up to `max_translation` metres at a random yaw (`scans` of them,
evenly spaced), as the evaluator's re-rendered queries are: a second visit's beam pattern and occlusions, not only
the same points seen from elsewhere. They join the drive's place group at their moved poses.

Place groups: every simulated drive is its own world (a seed makes a town), and every KITTI sequence is its
own place, so submaps of different sources are negatives of each other and never positives.

Relative paths in a recipe (KITTI root, cache, checkpoints, output) are resolved against the working
directory (`make model` runs from the repository root). A missing KITTI root is not an error: the recipe runs
on simulated data alone and the metadata records what was used.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from spherevlad_ros.core.geometry import gravity_aligned, transform_points, yaw_matrix
from spherevlad_ros.core.submaps import (
    SIDES,
    Submap,
    SubmapCache,
    SubmapConfig,
    build_one_sided_submaps,
    build_submaps,
    crop_radius,
    voxel_downsample,
)
from spherevlad_ros.io.datasets import KittiDataset, open_dataset
from spherevlad_ros.model.projection import ProjectionConfig, project_numpy

LOG = logging.getLogger(__name__)

RENDERED_ID = 1_000_000
"""Re-rendered submaps' ids start here, clear of the drive's own."""

DEFAULT_RECIPE: dict[str, Any] = {
    "seed": 0,
    "models": ["spherevlad++", "spherevlad"],
    "projection": {"bandwidth": 32, "radius": 50.0, "normalisation": "official", "subcolumns": 4},
    "network": {"variant": "invariant"},
    "submap": {"spacing": 3.0, "window": 20.0, "radius": 50.0, "voxel_size": 0.4, "max_scans": 40},
    "data": {
        "sim": [],
        "kitti": {"root": "../shared/data/kitti_mini/sequences", "sequences": [], "scans": True},
        "reproject_max_points": 20000,
        "extra_windows": [],
        "half_windows": [],
        "rendered_views": {},
    },
    "tuples": {"positive_radius": 8.0, "negative_radius": 16.0, "num_positives": 2, "num_negatives": 18},
    "augment": {"roll": True, "reproject_probability": 0.2, "max_translation": 1.0},
    "train": {},
    "train_per_model": {},
    "augment_per_model": {},
    "validation": {"sim": []},
    "output": {"dir": "spherevlad_ros/models", "checkpoint_dir": "runs/default_model", "cache_dir": "cache/submaps"},
}


def merge(base: dict, override: dict) -> dict:
    """Recursive dict merge (override wins; lists are replaced, not merged)."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def load_recipe(path: str | Path) -> dict:
    """The recipe in a YAML file, merged over DEFAULT_RECIPE."""
    text = Path(path).read_text()
    loaded = yaml.safe_load(text) or {}
    if not isinstance(loaded, dict):
        raise ValueError(f"{path}: a recipe must be a mapping at the top level")
    return merge(DEFAULT_RECIPE, loaded)


@dataclass
class Source:
    """Where a group of submaps comes from (recorded in the model metadata)."""

    kind: str  # "sim" or "kitti"
    spec: dict
    submaps: list[Submap] = field(repr=False, default_factory=list)

    def describe(self) -> dict:
        return {"kind": self.kind, **self.spec, "submaps": len(self.submaps)}


def sim_drive(spec: dict) -> Any:
    """The simulated drive a recipe entry describes (keys as `simulate_drive`'s arguments)."""
    from spherevlad_ros.sim.simulation import simulate_drive  # the simulator (trimesh, networkx): seconds to import

    return simulate_drive(**spec)


@dataclass(frozen=True)
class RenderedViews:
    """`views` re-rendered submaps per simulated submap: `scans` of its scans ray cast again from poses moved by up to
    `max_translation` metres (uniform over the disc) at a uniform random yaw."""

    views: int = 1
    max_translation: float = 5.0
    scans: int = 5

    def __post_init__(self) -> None:
        for key in ("views", "scans"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"data.rendered_views {key} must be a positive integer, got {value!r}")
        move = self.max_translation
        if isinstance(move, bool) or not isinstance(move, (int, float)) or not 0.0 <= move < 1e3:
            raise ValueError(f"data.rendered_views max_translation must be metres in [0, 1000), got {move!r}")

    @classmethod
    def from_recipe(cls, value: object) -> RenderedViews | None:
        """From the recipe's mapping (None when empty or absent)."""
        if not value:
            return None
        if not isinstance(value, dict) or set(value) - {"views", "max_translation", "scans"}:
            raise ValueError(f"data.rendered_views takes a mapping of views, max_translation and scans, got {value!r}")
        return cls(**value)


def rendered_submaps(
    drive: Any, config: SubmapConfig, *, submaps: Sequence[Submap], views: RenderedViews, seed: int
) -> list[Submap]:
    """`submaps` of `drive` (a simulated drive) re-rendered from moved poses, `views.views` per submap."""
    from spherevlad_ros.evaluation.protocol import Renderer  # the simulator: seconds to import

    poses = {float(f.stamp): f.pose for f in drive.frames}
    renderer = Renderer(drive.world, drive.sensor, poses, scans=views.scans, seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for s in submaps:
        for k in range(views.views):
            radius = views.max_translation * math.sqrt(rng.random())
            heading = rng.uniform(0.0, 2.0 * math.pi)
            T = yaw_matrix(rng.uniform(0.0, 2.0 * math.pi))
            T[:2, 3] = radius * math.cos(heading), radius * math.sin(heading)
            view = s.id * views.views + k  # the renderer seeds its scans' noise from the id
            points = renderer.query(replace(s, id=view), T, config)
            out.append(replace(s, id=RENDERED_ID + view, pose=s.pose @ T, points=points))
    return out


def window_config(submap_cfg: SubmapConfig, window: float) -> SubmapConfig:
    """`submap_cfg` with another window, thinned at the same step (max_scans scaled with the window)."""
    if not window > 0.0:
        raise ValueError(f"extra_windows must be positive lengths in metres, got {window!r}")
    scans = max(1, round(submap_cfg.max_scans * window / submap_cfg.window)) if submap_cfg.window > 0 else 1
    return replace(submap_cfg, window=float(window), max_scans=scans)


def sim_source(
    spec: dict,
    submap_cfg: SubmapConfig,
    cache: SubmapCache | None,
    extra_windows: Sequence[float] = (),
    half_windows: Sequence[str] = (),
    rendered: RenderedViews | None = None,
) -> Source:
    """Submaps of one simulated drive (cached by its arguments and the simulator's code).

    With `extra_windows` the drive is also cut with those (shorter, centred) windows at the same key poses, and with
    `half_windows` ("ahead", "behind") from the scans of one side of each key pose only, as a drive's first and last
    submaps are: the same places seen from fewer scans, added to the same place group so they are each other's
    positives. With `rendered`, re-rendered views of the first cut's submaps (`rendered_submaps`) are added too.
    """
    from spherevlad_ros.sim.simulation import code_fingerprint  # the simulator: seconds to import

    fingerprint = "sim:" + json.dumps({**spec, "code": code_fingerprint()}, sort_keys=True)
    simulated: list[Any] = []

    def simulation() -> Any:  # simulated once for all cuts, only on a cache miss
        if not simulated:
            simulated.append(sim_drive(spec))
        return simulated[0]

    def drive() -> list[Any]:
        return simulation().frames

    # (settings, cache key, builder) of every cut of the drive
    cuts: list[tuple[SubmapConfig, str, Callable[[Any, SubmapConfig], list[Submap]]]] = [
        (cfg, fingerprint, build_submaps)
        for cfg in [submap_cfg, *(window_config(submap_cfg, w) for w in extra_windows)]
    ]
    cuts += [
        (submap_cfg, f"{fingerprint}:{side}", partial(build_one_sided_submaps, side=side)) for side in half_windows
    ]
    per_cut: list[list[Submap]] = []
    for cfg, key, build in cuts:
        if cache is None:
            per_cut.append(build(drive(), cfg))
        else:
            per_cut.append(cache.get_or_build(drive, cfg, fingerprint=key, progress=False, build=build))
    if rendered is not None:
        render = partial(rendered_submaps, submaps=per_cut[0], views=rendered, seed=int(spec.get("seed", 0)))
        key = f"{fingerprint}:rendered:" + json.dumps(asdict(rendered), sort_keys=True)
        if cache is None:
            per_cut.append(render(simulation(), submap_cfg))
        else:
            per_cut.append(cache.get_or_build(simulation, submap_cfg, fingerprint=key, progress=False, build=render))
    return Source("sim", dict(spec), [s for cut in per_cut for s in cut])


def kitti_sources(spec: dict, submap_cfg: SubmapConfig) -> list[Source]:
    """Per KITTI sequence: its accumulated submaps plus (with `scans`) every single scan as a submap of its own."""
    root = Path(spec.get("root", ""))
    sequences = [str(s) for s in spec.get("sequences", [])]
    if not sequences or not root.is_dir():
        if sequences:
            LOG.warning("KITTI root %s is absent: training without real scans", root)
        return []
    out = []
    for seq in sequences:
        if not (root / seq).is_dir():
            LOG.warning("KITTI sequence %s is absent under %s: skipped", seq, root)
            continue
        frames = list(KittiDataset(root, seq))
        submaps = build_submaps(frames, submap_cfg)
        if spec.get("scans", True):
            for i, f in enumerate(frames):
                pose = gravity_aligned(f.pose)
                pts = transform_points(f.points[:, :3], np.linalg.inv(pose) @ f.pose)
                pts = voxel_downsample(crop_radius(pts, submap_cfg.radius), submap_cfg.voxel_size)
                submaps.append(Submap(10_000 + i, f.stamp, pose, pts, np.array([f.stamp]), 0.0))
        out.append(Source("kitti", {"root": str(root), "sequence": seq, "scans": len(frames)}, submaps))
    return out


def dataset_source(spec: dict, submap_cfg: SubmapConfig, cache: SubmapCache | None) -> Source:
    """Submaps of a user's dataset: {"kitti": root, "sequence": ..}, {"folder": .., "poses": ..} or {"bag": ..}."""
    dataset = open_dataset(spec)
    if cache is None:
        submaps = build_submaps(dataset, submap_cfg, progress=True)
    else:
        submaps = cache.get_or_build(dataset, submap_cfg, progress=True)
    return Source("dataset", {k: str(v) for k, v in spec.items()}, submaps)


def collect_sources(recipe: dict, key: str = "data", *, log: Callable[[str], None] = LOG.info) -> list[Source]:
    """All sources of a recipe section ("data" for training, "validation" for held-out drives)."""
    submap_cfg = SubmapConfig(**recipe["submap"])
    cache_dir = recipe["output"].get("cache_dir")
    cache = SubmapCache(Path(cache_dir)) if cache_dir else None
    section = recipe[key]
    sources = []
    extra_windows = [float(w) for w in section.get("extra_windows", [])]
    half_windows = [str(side) for side in section.get("half_windows", [])]
    if any(side not in SIDES for side in half_windows):
        raise ValueError(f"data.half_windows takes {SIDES}, got {half_windows}")
    rendered = RenderedViews.from_recipe(section.get("rendered_views"))
    for spec in section.get("sim", []):
        src = sim_source(spec, submap_cfg, cache, extra_windows, half_windows, rendered)
        log(f"{key}: sim {spec} -> {len(src.submaps)} submaps")
        sources.append(src)
    for spec in section.get("datasets", []):
        src = dataset_source(spec, submap_cfg, cache)
        log(f"{key}: dataset {spec} -> {len(src.submaps)} submaps")
        sources.append(src)
    if "kitti" in section:
        for src in kitti_sources(section["kitti"], submap_cfg):
            log(f"{key}: kitti {src.spec} -> {len(src.submaps)} submaps")
            sources.append(src)
    return sources


@dataclass
class TrainingData:
    """Submaps of every source, stacked: panoramas (M, 2b, 2b), positions, yaws, groups, points for re-projection."""

    panoramas: torch.Tensor
    positions: np.ndarray
    yaws: np.ndarray
    groups: np.ndarray
    distances: np.ndarray
    points: list[np.ndarray] = field(repr=False)
    sources: list[dict] = field(default_factory=list)

    @classmethod
    def from_sources(
        cls, sources: Sequence[Source], projection: ProjectionConfig, max_points: int = 20000, seed: int = 0
    ) -> TrainingData:
        rng = np.random.default_rng(seed)
        panos, pos, yaws, groups, dists, points = [], [], [], [], [], []
        for g, src in enumerate(sources):
            for s in src.submaps:
                panos.append(project_numpy(s.points, projection))
                pos.append(s.pose[:3, 3])
                yaws.append(float(np.arctan2(s.pose[1, 0], s.pose[0, 0])))
                groups.append(g)
                dists.append(s.distance)
                pts = s.points
                if max_points and len(pts) > max_points:
                    pts = pts[rng.choice(len(pts), max_points, replace=False)]
                points.append(pts.astype(np.float16))
        if not panos:
            raise ValueError("the recipe produced no submaps")
        return cls(
            panoramas=torch.from_numpy(np.stack(panos)),
            positions=np.asarray(pos, np.float64),
            yaws=np.asarray(yaws),
            groups=np.asarray(groups, np.int64),
            distances=np.asarray(dists),
            points=points,
            sources=[s.describe() for s in sources],
        )

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def real(self) -> np.ndarray:
        """Per submap: whether it comes from real scans (every source but the simulator; none without sources)."""
        if not self.sources:
            return np.zeros(len(self.groups), bool)
        return np.array([src["kind"] != "sim" for src in self.sources], bool)[self.groups]

    def point_getter(self) -> Callable[[int], np.ndarray]:
        return lambda i: self.points[i].astype(np.float32)

    def fingerprint(self) -> str:
        """Hash of the panoramas and positions (what the model was trained on)."""
        h = hashlib.sha256(self.panoramas.numpy().tobytes())
        h.update(self.positions.tobytes())
        return h.hexdigest()[:16]
