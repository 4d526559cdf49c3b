"""Place recognition on held-out real KITTI scans: density, viewpoint and offset sweeps, every descriptor side by side.

The measurement protocol of issue #12, on ../shared/data/kitti_mini (six sequences of 10 HDL-64 scans):

- Each sequence's 10 scans are fused with the ground-truth poses (KittiDataset: poses.txt is in the camera
  frame, calib.txt's Tr maps LiDAR to camera, so the poses are conjugated into the LiDAR frame) into a local
  map. For a density cell the whole map is voxelised at that size (0 = raw) before anything is cut from it.
- Database: for every sequence (00-05; 00-02 are distractors only) a submap is cut at frames 0 and 9: the
  map points within `--radius` m (3-D) of the frame's pose, in its gravity-aligned frame. 12 entries.
- Queries: from the held-out sequences 03-05, cut the same way at frames 1-8 (24 positions, taken in turn)
  from the pose moved by a horizontal offset and turned by a yaw in the gravity-aligned frame (seeded).
- A query is correct when its nearest database entry (the descriptor's own distance) is of the same sequence
  and within `--success-radius` (default 10 m, horizontal) of the query's pose. Every query has a database
  entry of its own sequence within 9.5 m (frames 0 and 9 are at most 11.8 m apart, offsets at most 4.3 m).
  "same seq" in the JSON counts the nearest entry being of the right sequence at any distance.
- Drift (the issue's figure): per query, d(q, q0) / min d(q0, database entries of the other sequences), where
  q0 is the descriptor of the unperturbed query (same frame, zero yaw, zero offset, same density); the
  median over the queries of a cell. 0 means the perturbation did not move the descriptor, 1 that it moved
  it as far as the nearest other place.

Sweeps (one table each, a row per descriptor, R@1 then drift):

- density: map voxelised at 0.1 / 0.25 / 0.4 / 0.8 m and raw; `--queries` queries at a random yaw in
  [0, 360) and a random offset uniform in [-3, 3] m along x and y (the same draws at every density);
- viewpoint: yaw 0, 15, ..., 180 deg at zero offset, one query per position (24 a cell), map at `--voxel`;
- offset: 0 / 1 / 2 / 3 m in a random direction at a random yaw (the same draws at every magnitude, so
  the 0 m cell is "random yaw only"), `--queries` queries a cell, map at `--voxel`.

    .venv/bin/python bench/place_recognition.py [--model PATH ...] [--json OUT] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.geometry import gravity_aligned, transform_points
from spherevlad_ros.core.submaps import crop_radius, voxel_downsample
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.evaluation.protocol import distance_matrix, encode, perturbation
from spherevlad_ros.io.datasets import KittiDataset

REPO = Path(__file__).resolve().parent.parent
DEFAULT_ROOT = REPO.parent / "shared" / "data" / "kitti_mini" / "sequences"
SEQUENCES = ("00", "01", "02", "03", "04", "05")
QUERY_SEQUENCES = ("03", "04", "05")
DATABASE_FRAMES = (0, 9)
QUERY_FRAMES = tuple(range(1, 9))
DENSITIES = (0.1, 0.25, 0.4, 0.8, 0.0)
YAWS_DEG = tuple(range(0, 181, 15))
OFFSETS_M = (0.0, 1.0, 2.0, 3.0)


@dataclass
class Place:
    """A cut position: its sequence and T_world_submap (gravity aligned, possibly perturbed)."""

    sequence: str
    pose: np.ndarray


class Maps:
    """The fused local maps of the sequences (world frame of each sequence), voxelised on demand and cached."""

    def __init__(self, root: Path, sequences: Sequence[str]) -> None:
        self.raw: dict[str, np.ndarray] = {}
        self.poses: dict[str, np.ndarray] = {}
        for seq in sequences:
            ds = KittiDataset(root, seq)
            frames = [ds[i] for i in range(10)]
            self.raw[seq] = np.concatenate([transform_points(f.points[:, :3], f.pose) for f in frames])
            self.poses[seq] = np.stack([gravity_aligned(f.pose) for f in frames])
        self._voxelised: dict[tuple[str, float], np.ndarray] = {}

    def map(self, seq: str, voxel: float) -> np.ndarray:
        if voxel <= 0:
            return self.raw[seq]
        key = (seq, float(voxel))
        if key not in self._voxelised:
            self._voxelised[key] = voxel_downsample(self.raw[seq], voxel)
        return self._voxelised[key]

    def cut(self, place: Place, voxel: float, radius: float) -> np.ndarray:
        """The map points within `radius` of the place, in its frame."""
        world = self.map(place.sequence, voxel)
        # A horizontal pre-crop in the world frame keeps the transform to the points that can survive.
        centre = place.pose[:2, 3]
        near = world[np.sum((world[:, :2] - centre) ** 2, axis=1) <= radius * radius]
        return crop_radius(transform_points(near, np.linalg.inv(place.pose)), radius)


def encode_places(
    descriptors: dict[str, Descriptor], cut: Callable[[Place], np.ndarray], places: Sequence[Place], batch: int
) -> dict[str, np.ndarray]:
    """Descriptors of the places for every descriptor, cutting `batch` clouds at a time (raw maps are large)."""
    parts: dict[str, list[np.ndarray]] = {label: [] for label in descriptors}
    for start in range(0, len(places), batch):
        clouds = [cut(p) for p in places[start : start + batch]]
        for label, desc in descriptors.items():
            parts[label].append(encode(desc, clouds, batch))
    return {label: np.concatenate(p) for label, p in parts.items()}


@dataclass
class Queries:
    """Query places, the index of each one's unperturbed position, and the unperturbed positions."""

    places: list[Place]
    position: np.ndarray


def positions(maps: Maps, sequences: Sequence[str] = QUERY_SEQUENCES) -> list[Place]:
    return [Place(seq, maps.poses[seq][f]) for seq in sequences for f in QUERY_FRAMES]


def perturbed(base: list[Place], n: int, draws: np.ndarray) -> Queries:
    """n queries cycling through `base`, query i moved by draws[i] = (dx, dy, yaw) in its gravity-aligned frame."""
    index = np.arange(n) % len(base)
    places = [Place(base[i].sequence, base[i].pose @ perturbation(*d)) for i, d in zip(index, draws, strict=True)]
    return Queries(places, index)


def score(
    desc: Descriptor,
    q: np.ndarray,
    q0: np.ndarray,
    db: np.ndarray,
    queries: Queries,
    base: list[Place],
    database: list[Place],
    success_radius: float,
) -> dict[str, Any]:
    """R@1, same-sequence rate and median drift of one cell."""
    d = distance_matrix(desc, q, db)
    nearest = np.argmin(d, axis=1)
    db_seq = np.array([p.sequence for p in database])
    q_seq = np.array([p.sequence for p in queries.places])
    gap = np.array(
        [np.linalg.norm(p.pose[:2, 3] - database[j].pose[:2, 3]) for p, j in zip(queries.places, nearest, strict=True)]
    )
    same = db_seq[nearest] == q_seq
    correct = same & (gap <= success_radius)
    # Drift: how far the perturbation moved each descriptor, relative to the nearest other place.
    d0 = distance_matrix(desc, q0, db)
    base_seq = np.array([p.sequence for p in base])
    other = np.where(db_seq[None, :] != base_seq[:, None], d0, np.inf).min(axis=1)
    moved = np.array([distance_matrix(desc, q[i : i + 1], q0[k : k + 1])[0, 0] for i, k in enumerate(queries.position)])
    drift = moved / np.maximum(other[queries.position], 1e-12)
    return {
        "recall_at_1": float(correct.mean()),
        "same_sequence": float(same.mean()),
        "drift_median": float(np.median(drift)),
        "queries": len(q),
    }


def load_descriptors(models: list[Path], radius: float) -> dict[str, Descriptor]:
    from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor

    out: dict[str, Descriptor] = {}
    for path in models:
        desc = SphereVladDescriptor(path, device="cpu")
        label = desc.name if desc.name not in out else f"{desc.name} ({path.name})"
        out[label] = desc
    out["scancontext"] = ScanContextDescriptor()
    out["histogram"] = HistogramDescriptor(max_range=radius)
    return out


def table(title: str, cells: Sequence[str], results: dict[str, dict[str, dict[str, Any]]], key: str) -> str:
    width = max(len(label) for label in results) + 2
    head = f"{title:<{width}}" + "".join(f"{c:>8}" for c in cells)
    rows = [head]
    for label, row in results.items():
        if key == "recall_at_1":
            rows.append(f"{label:<{width}}" + "".join(f"{100 * row[c][key]:8.1f}" for c in cells))
        else:
            rows.append(f"{label:<{width}}" + "".join(f"{row[c][key]:8.2f}" for c in cells))
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="kitti_mini sequences folder")
    p.add_argument(
        "--model", type=Path, action="append", default=[], help="model file (repeatable; default: the shipped two)"
    )
    p.add_argument("--queries", type=int, default=120, help="queries per density / offset cell (default 120)")
    p.add_argument(
        "--query-sequences",
        nargs="+",
        default=list(QUERY_SEQUENCES),
        help="where queries come from (default the held-out 03 04 05; 00 01 02 are the training sequences, for "
        "choices that must not look at held-out data)",
    )
    p.add_argument("--voxel", type=float, default=0.4, help="map voxel of the viewpoint and offset sweeps (m)")
    p.add_argument("--radius", type=float, default=50.0, help="submap radius (m)")
    p.add_argument("--success-radius", type=float, default=10.0, help="metres, horizontal (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", type=Path, default=None, help="write every figure here")
    args = p.parse_args()
    set_torch_threads(args.threads)
    if not args.root.is_dir():
        raise SystemExit(f"place_recognition: {args.root} is absent (the real KITTI scans live in ../shared)")
    if not args.model:
        from spherevlad_ros.model.model_file import default_model_path

        args.model = [default_model_path("spherevlad++"), default_model_path("spherevlad")]

    t0 = time.perf_counter()
    maps = Maps(args.root, SEQUENCES)
    descriptors = load_descriptors(args.model, args.radius)
    database = [Place(seq, maps.poses[seq][f]) for seq in SEQUENCES for f in DATABASE_FRAMES]
    base = positions(maps, args.query_sequences)
    rng = np.random.default_rng(args.seed)
    n = args.queries
    random_draws = np.column_stack([rng.uniform(-3.0, 3.0, (n, 2)), rng.uniform(0.0, 2 * np.pi, n)])
    offset_yaw, offset_dir = rng.uniform(0.0, 2 * np.pi, n), rng.uniform(0.0, 2 * np.pi, n)
    print(
        f"KITTI {', '.join(SEQUENCES)} (queries from {', '.join(args.query_sequences)}): "
        f"database {len(database)} submaps "
        f"(frames {DATABASE_FRAMES}), {len(base)} query positions (frames 1-8), radius {args.radius:g} m, success "
        f"radius {args.success_radius:g} m, seed {args.seed}; maps fused in {time.perf_counter() - t0:.1f} s"
    )

    fixed: dict[float, tuple[dict[str, np.ndarray], dict[str, np.ndarray]]] = {}

    def cell(voxel: float, queries: Queries) -> dict[str, dict[str, Any]]:
        def cut(place: Place) -> np.ndarray:
            return maps.cut(place, voxel, args.radius)

        if voxel not in fixed:  # database and unperturbed queries, once per density
            fixed[voxel] = (
                encode_places(descriptors, cut, database, args.batch),
                encode_places(descriptors, cut, base, args.batch),
            )
        db, q0 = fixed[voxel]
        q = encode_places(descriptors, cut, queries.places, args.batch)
        return {
            label: score(desc, q[label], q0[label], db[label], queries, base, database, args.success_radius)
            for label, desc in descriptors.items()
        }

    def sweep(cells: dict[str, tuple[float, Queries]]) -> dict[str, dict[str, dict[str, Any]]]:
        out: dict[str, dict[str, dict[str, Any]]] = {label: {} for label in descriptors}
        for name, (voxel, queries) in cells.items():
            for label, figures in cell(voxel, queries).items():
                out[label][name] = figures
        return out

    report: dict[str, Any] = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "model"},
        "models": [str(m) for m in args.model],
        "descriptors": {label: d.identity for label, d in descriptors.items()},
    }
    random_queries = perturbed(base, n, random_draws)
    density_cells = {("raw" if v <= 0 else f"{v:g} m"): (v, random_queries) for v in DENSITIES}
    view_cells = {f"{y}": (args.voxel, perturbed(base, len(base), np.array([[0.0, 0.0, np.deg2rad(y)]] * len(base))))
                  for y in YAWS_DEG}  # fmt: skip
    offset_cells = {
        f"{o:g} m": (
            args.voxel,
            perturbed(base, n, np.column_stack([o * np.cos(offset_dir), o * np.sin(offset_dir), offset_yaw])),
        )
        for o in OFFSETS_M
    }
    for name, cells, title in (
        ("density", density_cells, "density"),
        ("viewpoint", view_cells, "yaw (deg)"),
        ("offset", offset_cells, "offset"),
    ):
        t = time.perf_counter()
        results = sweep(cells)
        report[name] = results
        extra = "" if name == "density" else f", map at {args.voxel:g} m"
        print(f"\n{name} sweep: R@1 (%){extra}, {time.perf_counter() - t:.0f} s")
        print(table(title, list(cells), results, "recall_at_1"))
        print(f"{name} sweep: median drift")
        print(table(title, list(cells), results, "drift_median"))
    voxel_cell = next((c for c, (v, _) in density_cells.items() if v == args.voxel), None)
    print("\ndrift summary (median): yaw + offset = density sweep at the sweep voxel; yaw only = offset sweep 0 m")
    for label in descriptors:
        yo = report["density"][label][voxel_cell]["drift_median"] if voxel_cell else float("nan")
        print(f"  {label:<28} yaw + offset {yo:5.2f}   yaw only {report['offset'][label]['0 m']['drift_median']:5.2f}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"figures: {args.json}")


if __name__ == "__main__":
    main()
