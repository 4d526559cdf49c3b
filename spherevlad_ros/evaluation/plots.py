"""PNG plots of an evaluation report (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
from matplotlib import pyplot as plt

from spherevlad_ros.core.geometry import align_rigid, transform_points
from spherevlad_ros.core.types import LoopCandidate
from spherevlad_ros.model.snr import plot_assignment_histogram

CURVE_SETS = ("perturbed", "revisits_same", "revisits_reverse", "revisits_oblique", "sweep_0", "sweep_180")


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_recall_curves(report: dict[str, Any], path: str | Path) -> Path | None:
    """Recall@N (N = 1..25) per query set, one line per descriptor; None when there is nothing to plot."""
    descriptors = report["descriptors"]
    sets = [s for s in CURVE_SETS if any(s in d["sets"] for d in descriptors.values())]
    if not sets:
        return None
    cols = min(3, len(sets))
    rows = (len(sets) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), sets, strict=False):
        for label, d in descriptors.items():
            r = d["sets"].get(name)
            if r is None:
                continue
            n = range(1, len(r["recall"]) + 1)
            ax.plot(n, [100 * v for v in r["recall"]], marker=".", label=f"{label} (@1 {100 * r['recall_at_1']:.1f})")
        queries = next((d["sets"][name]["queries"] for d in descriptors.values() if name in d["sets"]), 0)
        ax.set_title(f"{name} ({queries} queries)")
        ax.set_xlabel("N")
        ax.set_ylabel("Recall@N (%)")
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", loc="lower right")
    for ax in axes.ravel()[len(sets) :]:
        ax.axis("off")
    return _save(fig, path)


def plot_recall_vs_yaw(report: dict[str, Any], path: str | Path) -> Path | None:
    """Recall@1 of the viewpoint sweep against the query yaw, one line per descriptor."""
    descriptors = {k: d for k, d in report["descriptors"].items() if d.get("recall_at_1_vs_yaw")}
    if not descriptors:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, d in descriptors.items():
        items = sorted((float(y), r) for y, r in d["recall_at_1_vs_yaw"].items())
        ax.plot([y for y, _ in items], [100 * r for _, r in items], marker="o", label=label)
    ax.set_xlabel("query yaw (deg)")
    ax.set_ylabel("Recall@1 (%)")
    ax.set_xticks(range(0, 181, 30))
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Viewpoint sweep")
    return _save(fig, path)


def plot_clusters(report: dict[str, Any], path: str | Path) -> Path | None:
    """NetVLAD cluster-assignment histogram of the SphereVLAD descriptors (the SNR diagnostic)."""
    reports = {k: d["_snr_report"] for k, d in report["descriptors"].items() if d.get("_snr_report") is not None}
    if not reports:
        return None
    return plot_assignment_histogram(reports, path)


def plot_all(report: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """Every plot that applies to the report, in `out_dir`; returns the files written."""
    out_dir = Path(out_dir)
    written = [
        plot_recall_curves(report, out_dir / "recall_at_n.png"),
        plot_recall_vs_yaw(report, out_dir / "recall_vs_yaw.png"),
        plot_clusters(report, out_dir / "cluster_assignment.png"),
    ]
    return [p for p in written if p is not None]


CLOSURE_KINDS = {
    "right place and relative pose": "tab:green",
    "right place, relative pose off": "tab:orange",
    "places apart, relative pose fits": "tab:olive",
    "wrong place": "tab:red",
    "closure (no ground truth)": "tab:green",
}


def closure_kind(mark: dict[str, Any] | None) -> str:
    """Legend entry of a closure: the place test and the relative-pose test, both."""
    if mark is None:
        return "closure (no ground truth)"
    if mark["correct"]:
        return "right place and relative pose" if mark.get("constraint_ok") else "right place, relative pose off"
    return "places apart, relative pose fits" if mark.get("constraint_ok") else "wrong place"


def plot_replay(
    path: Path,
    submaps: list[Any],
    candidates: list[LoopCandidate],
    evaluation: dict[str, Any] | None,
    optimised: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """PNG of the drive (ground truth where known, odometry and pose graph aligned onto it), coloured by time,
    with the closures by kind and the revisits no closure found."""
    odo = np.array([s[2][:3, 3] for s in submaps]).reshape(-1, 3)
    stamps = np.array([s[1] for s in submaps], dtype=np.float64)
    gt_xy = np.asarray((evaluation or {}).get("gt_positions", np.zeros((0, 2))), np.float64).reshape(-1, 2)
    ok = np.isfinite(gt_xy).all(axis=1) if len(gt_xy) == len(odo) else np.zeros(len(odo), bool)
    base = odo[:, :2].copy()
    lines: list[tuple[np.ndarray, str, str]] = []
    if ok.sum() >= 3:
        gt = np.c_[gt_xy, np.zeros(len(odo))]

        def onto_truth(points: np.ndarray) -> np.ndarray:
            return transform_points(points, align_rigid(points[ok], gt[ok]))

        base = onto_truth(odo)[:, :2]
        base[ok] = gt_xy[ok]
        lines.append((gt, "black", "ground truth"))
        lines.append((onto_truth(odo), "tab:blue", "odometry"))
        if optimised is not None and len(optimised) == len(odo):
            lines.append((onto_truth(optimised[:, :3, 3]), "tab:orange", "pose graph"))
    span = np.ptp(base, axis=0) if len(base) else np.ones(2)
    ratio = float(np.clip((span[0] + 10.0) / (span[1] + 10.0), 0.5, 3.0))
    fig, ax = plt.subplots(figsize=(6.0 * ratio + 2.0, 6.0) if ratio >= 1 else (8.0, 6.0 / ratio))
    for xy, color, label in lines:
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=0.9, alpha=0.8, label=label)
    points = ax.scatter(
        base[:, 0],
        base[:, 1],
        c=stamps - (stamps[0] if len(stamps) else 0.0),
        cmap="viridis",
        s=10,
        zorder=3,
        label="ground truth (colour: time)" if ok.sum() >= 3 else "odometry (colour: time)",
    )
    fig.colorbar(points, ax=ax, shrink=0.7, label="time since start [s]")
    row = {int(s[0]): k for k, s in enumerate(submaps)}
    marks = (evaluation or {}).get("per_candidate") or [None] * len(candidates)
    labelled: set[str] = set()
    for c, mark in zip(candidates, marks, strict=False):
        if c.query_id not in row or c.match_id not in row:
            continue
        a, b = base[row[c.query_id]], base[row[c.match_id]]
        kind = closure_kind(mark)
        color = CLOSURE_KINDS[kind]
        ax.plot(
            [a[0], b[0]], [a[1], b[1]], "-", color=color, lw=2.0, zorder=4, label=None if kind in labelled else kind
        )
        labelled.add(kind)
    missed = [row[i] for i in (evaluation or {}).get("missed", []) if i in row]
    if missed:
        ax.plot(base[missed, 0], base[missed, 1], "x", color="tab:red", ms=7, zorder=5, label="revisit, no closure")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "loop closures")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)
