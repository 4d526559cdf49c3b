"""PNG plots of an evaluation report (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
from matplotlib import pyplot as plt

from spherevlad_ros.core.geometry import align_points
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


def plot_replay(
    path: Path,
    submaps: list[Any],
    candidates: list[LoopCandidate],
    evaluation: dict[str, Any] | None,
    optimised: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """PNG of the trajectory (ground truth when known, else odometry) with the closures drawn."""
    odo = np.array([s[2][:3, 3] for s in submaps]).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(8, 8))
    if evaluation is not None and len(odo) >= 3 and np.isfinite(evaluation["gt_positions"]).all():
        gt = np.c_[evaluation["gt_positions"], np.zeros(len(odo))]
        ax.plot(gt[:, 0], gt[:, 1], "k-", lw=1.0, label="ground truth")
        xy = align_points(odo, gt)[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=0.8, alpha=0.8, label="KISS-ICP odometry")
        if optimised is not None and len(optimised) == len(odo):
            o = align_points(optimised[:, :3, 3], gt)
            ax.plot(o[:, 0], o[:, 1], "-", color="tab:orange", lw=0.8, label="pose graph")
        base = gt[:, :2]
    else:
        ax.plot(odo[:, 0], odo[:, 1], "-", color="tab:blue", lw=1.0, label="KISS-ICP odometry")
        base = odo[:, :2]
    row = {int(s[0]): k for k, s in enumerate(submaps)}
    marks = (evaluation or {}).get("per_candidate") or [None] * len(candidates)
    labelled = set()
    for c, mark in zip(candidates, marks, strict=False):
        if c.query_id not in row or c.match_id not in row:
            continue
        a, b = base[row[c.query_id]], base[row[c.match_id]]
        if mark is None:
            kind = "closure"
        elif mark["correct"]:
            kind = "correct closure"
        elif mark.get("constraint_ok"):
            kind = "places further apart, right relative pose"
        else:
            kind = "wrong closure"
        color = {"wrong closure": "tab:red", "places further apart, right relative pose": "tab:olive"}.get(
            kind, "tab:green"
        )
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color=color, lw=2.0, label=None if kind in labelled else kind)
        ax.plot(a[0], a[1], "o", color=color, ms=3)
        labelled.add(kind)
    ax.set_aspect("equal", adjustable="datalim")  # a square plot even for a long, straight drive
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "loop closures")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)
