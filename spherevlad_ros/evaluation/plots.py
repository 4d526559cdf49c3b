"""PNG plots of an evaluation report (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
from matplotlib import pyplot as plt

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
    from spherevlad_ros.model.snr import plot_assignment_histogram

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
