"""Quick held-out check used while training: Recall@1 of natural revisits, split by direction.

A query is a submap whose true match (within `radius` metres) exists earlier in the same drive more than
`exclude_m` metres of travel back; it retrieves its nearest descriptor among those earlier submaps only, and
counts as a success when the retrieved submap lies within `radius`. Revisits are "same" when the headings
differ by less than 90 degrees and "reverse" otherwise. (The full paper protocol lives in
`spherevlad_ros.evaluation`; this is the cheap monitor the trainer and the shipped-model test use.)
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


@torch.no_grad()
def encode(
    model: nn.Module, panoramas: torch.Tensor, batch: int = 16, device: torch.device | None = None
) -> np.ndarray:
    """Descriptors (M, D) of panoramas (M, 2b, 2b) with the model in eval mode (its mode is restored)."""
    was_training = model.training
    model.eval()
    device = device or next(model.parameters()).device
    out = [model(panoramas[i : i + batch].unsqueeze(1).to(device)).cpu() for i in range(0, len(panoramas), batch)]
    model.train(was_training)
    return torch.cat(out).numpy()


def revisit_recall(
    descriptors: np.ndarray,
    positions: np.ndarray,
    yaws: np.ndarray,
    distances: np.ndarray,
    groups: np.ndarray | None = None,
    radius: float = 5.0,
    exclude_m: float = 50.0,
) -> dict[str, float]:
    """Recall@1 over revisit queries: {"same", "reverse", "all", "n_same", "n_reverse"} (NaN when no query)."""
    m = len(descriptors)
    groups = np.zeros(m, np.int64) if groups is None else np.asarray(groups)
    hits = {"same": [], "reverse": []}
    pos = np.asarray(positions)[:, :2]
    for q in range(m):
        earlier = np.flatnonzero((groups == groups[q]) & (distances < distances[q] - exclude_m))
        if len(earlier) == 0:
            continue
        geo = np.linalg.norm(pos[earlier] - pos[q], axis=1)
        if geo.min() > radius:
            continue
        true = earlier[np.argmin(geo)]
        dyaw = abs((yaws[q] - yaws[true] + np.pi) % (2 * np.pi) - np.pi)
        kind = "same" if dyaw < np.pi / 2 else "reverse"
        best = earlier[np.argmin(((descriptors[earlier] - descriptors[q]) ** 2).sum(1))]
        hits[kind].append(float(np.linalg.norm(pos[best] - pos[q]) <= radius))
    out: dict[str, float] = {}
    for kind, h in hits.items():
        out[kind] = float(np.mean(h)) if h else float("nan")
        out[f"n_{kind}"] = float(len(h))
    both = hits["same"] + hits["reverse"]
    out["all"] = float(np.mean(both)) if both else float("nan")
    return out
