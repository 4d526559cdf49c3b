"""The paper's SNR diagnostic of NetVLAD cluster usage, and the cluster-assignment histogram plot.

Definitions used here: every local feature of every submap is assigned to the centroid with its highest
soft assignment. A centroid is ACTIVE when it receives at least `min_share` of all features (default half
of the uniform share, 1 / (2K): 1.5625 % for K = 32). SNR = N_active / (N_total - N_active) (infinite when
every centroid is active). The soft mass (mean soft assignment per centroid) is reported beside it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class SnrReport:
    """Cluster usage over a set of submaps."""

    num_clusters: int
    num_features: int
    hard_fraction: np.ndarray
    """(K,) share of local features whose highest assignment is each centroid (sums to 1)."""
    soft_fraction: np.ndarray
    """(K,) mean soft assignment of each centroid (sums to 1)."""
    active: np.ndarray
    """(K,) bool: hard_fraction >= min_share."""
    min_share: float

    @property
    def n_active(self) -> int:
        """Number of active centroids."""
        return int(self.active.sum())

    @property
    def snr(self) -> float:
        """N_active / (N_total - N_active); inf when all centroids are active."""
        inactive = self.num_clusters - self.n_active
        return float("inf") if inactive == 0 else self.n_active / inactive

    def summary(self) -> dict[str, float | int]:
        """Headline figures as a plain dict."""
        return {
            "clusters": self.num_clusters,
            "features": self.num_features,
            "active": self.n_active,
            "snr": self.snr,
            "min_share": self.min_share,
        }


def assignment_statistics(assignments: torch.Tensor | np.ndarray, min_share: float | None = None) -> SnrReport:
    """SNR report from soft assignments [B, K, N] (or [K, N]) of B submaps' N local features."""
    a = torch.as_tensor(assignments).detach().to("cpu", torch.float64)
    if a.dim() == 2:
        a = a.unsqueeze(0)
    if a.dim() != 3 or a.size(1) < 1 or a.size(0) * a.size(2) == 0:
        raise ValueError(f"assignments must have shape [B, K, N] with B*N > 0, got {tuple(a.shape)}")
    k = a.size(1)
    share = 0.5 / k if min_share is None else float(min_share)
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"min_share must be in [0, 1], got {min_share}")
    flat = a.permute(1, 0, 2).reshape(k, -1)
    hard = torch.bincount(flat.argmax(dim=0), minlength=k).double()
    hard_fraction = (hard / hard.sum()).numpy()
    soft_fraction = (flat.sum(dim=1) / flat.sum()).numpy()
    return SnrReport(k, int(flat.size(1)), hard_fraction, soft_fraction, hard_fraction >= share, share)


def model_statistics(
    model, clouds: Sequence[np.ndarray], *, batch_size: int = 16, min_share: float | None = None
) -> SnrReport:
    """SNR report of a LoadedModel (or anything with `project` and `soft_assignments`) over submaps."""
    if len(clouds) == 0:
        raise ValueError("need at least one submap for the SNR diagnostic")
    parts = []
    for start in range(0, len(clouds), batch_size):
        panoramas = np.stack([model.project(c) for c in clouds[start : start + batch_size]])
        parts.append(model.soft_assignments(torch.from_numpy(panoramas).unsqueeze(1)).cpu())
    return assignment_statistics(torch.cat(parts), min_share)


def plot_assignment_histogram(
    reports: SnrReport | Mapping[str, SnrReport], path: str | Path, title: str = "NetVLAD cluster assignment"
) -> Path:
    """Bar chart of the share of features per cluster (one bar group per report), saved to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    if isinstance(reports, SnrReport):
        reports = {"model": reports}
    if not reports:
        raise ValueError("no report to plot")
    k = max(r.num_clusters for r in reports.values())
    width = 0.8 / len(reports)
    fig, ax = plt.subplots(figsize=(10, 4))
    for i, (label, report) in enumerate(reports.items()):
        xs = np.arange(report.num_clusters) + (i - (len(reports) - 1) / 2) * width
        snr = "inf" if np.isinf(report.snr) else f"{report.snr:.2f}"
        ax.bar(
            xs,
            100.0 * report.hard_fraction,
            width=width,
            label=f"{label}: {report.n_active}/{report.num_clusters} active, SNR {snr}",
        )
    share = next(iter(reports.values())).min_share
    ax.axhline(100.0 * share, color="k", linestyle="--", linewidth=1, label=f"active threshold {100 * share:.2f} %")
    ax.set_xticks(np.arange(k))
    ax.set_xlabel("cluster")
    ax.set_ylabel("features assigned (%)")
    ax.set_title(title)
    ax.legend(fontsize="small")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
