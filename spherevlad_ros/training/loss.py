"""Lazy quadruplet loss (Uy & Lee, PointNetVLAD, CVPR 2018), as SphereVLAD++ trains with it.

    L = R_{i,j}[m1 + d(a, p_i) - d(a, n_j)]_+  +  R_{i,k}[m2 + d(a, p_i) - d(n*, n_k)]_+

with d the squared L2 distance, [.]_+ the hinge, and R the reduction over the (positive, negative) pairs:
"max" is the paper's formula (the hardest pair only, the "lazy" part), "mean" averages every pair, as the
official code's loss does. The batch dimension is always averaged.

The default is "max": it is the formula of the paper, and it only sends gradient through the hardest positive
and negatives, which lets the trainer back-propagate through 5 of the 22 panoramas of a tuple (see
`hardest_indices`): 1.5x (exact) to 5x (cached mining) the tuples per second on CPU, see bench/train.py.
"""

from __future__ import annotations

import torch

REDUCTIONS = ("max", "mean")


def _sq_dist(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared L2 distance between x (B, D) and each row of y (B, K, D): (B, K)."""
    return ((y - x.unsqueeze(1)) ** 2).sum(-1)


def lazy_quadruplet_loss(
    anchor: torch.Tensor,
    positives: torch.Tensor,
    negatives: torch.Tensor,
    other: torch.Tensor,
    margin1: float = 0.5,
    margin2: float = 0.2,
    reduction: str = "max",
) -> torch.Tensor:
    """Loss of a batch of tuples: anchor (B, D), positives (B, P, D), negatives (B, N, D), other (B, D) -> scalar."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if anchor.dim() != 2 or positives.dim() != 3 or negatives.dim() != 3 or other.dim() != 2:
        raise ValueError("expected anchor (B, D), positives (B, P, D), negatives (B, N, D), other (B, D)")
    d_pos = _sq_dist(anchor, positives)  # (B, P)
    d_neg = _sq_dist(anchor, negatives)  # (B, N)
    d_other = _sq_dist(other, negatives)  # (B, N)
    first = (margin1 + d_pos.unsqueeze(2) - d_neg.unsqueeze(1)).clamp(min=0.0)  # (B, P, N)
    second = (margin2 + d_pos.unsqueeze(2) - d_other.unsqueeze(1)).clamp(min=0.0)
    if reduction == "max":
        per_tuple = first.flatten(1).max(1).values + second.flatten(1).max(1).values
    else:
        per_tuple = first.flatten(1).mean(1) + second.flatten(1).mean(1)
    return per_tuple.mean()


def split_tuple(embeddings: torch.Tensor, num_positives: int, num_negatives: int) -> tuple[torch.Tensor, ...]:
    """Split (B, 1 + P + N + 1, D) tuple embeddings into anchor, positives, negatives, other."""
    p, n = num_positives, num_negatives
    if embeddings.dim() != 3 or embeddings.shape[1] != 2 + p + n:
        raise ValueError(f"expected (B, {2 + p + n}, D) embeddings, got {tuple(embeddings.shape)}")
    return embeddings[:, 0], embeddings[:, 1 : 1 + p], embeddings[:, 1 + p : 1 + p + n], embeddings[:, -1]


@torch.no_grad()
def hardest_indices(embeddings: torch.Tensor, num_positives: int, num_negatives: int) -> torch.Tensor:
    """Positions inside each tuple (B, 5) of anchor, hardest positive, hardest negative, other, hardest other-negative.

    With reduction "max" the loss of a tuple equals the loss of the 5-element tuple (anchor, [p*], [n*], other,
    with the second term on [n**]) made of these, so only they need gradient. Because the two hinge terms share
    the positive and the hinge is monotonic, max_{i,j}[m + d_pos_i - d_neg_j]_+ = [m + max_i d_pos_i - min_j d_neg_j]_+.
    """
    a, pos, neg, oth = split_tuple(embeddings, num_positives, num_negatives)
    d_pos = _sq_dist(a, pos)
    d_neg = _sq_dist(a, neg)
    d_oth = _sq_dist(oth, neg)
    p_star = d_pos.argmax(1) + 1
    n_star = d_neg.argmin(1) + 1 + num_positives
    k_star = d_oth.argmin(1) + 1 + num_positives
    b = embeddings.shape[0]
    zero = torch.zeros(b, dtype=torch.long, device=embeddings.device)
    last = torch.full((b,), 1 + num_positives + num_negatives, dtype=torch.long, device=embeddings.device)
    return torch.stack([zero, p_star, n_star, last, k_star], 1)


def reduced_quadruplet_loss(five: torch.Tensor, margin1: float = 0.5, margin2: float = 0.2) -> torch.Tensor:
    """The "max" loss from the 5 selected embeddings (B, 5, D) in `hardest_indices` order."""
    a, p, n, o, k = five.unbind(1)
    d_pos = ((a - p) ** 2).sum(-1)
    first = (margin1 + d_pos - ((a - n) ** 2).sum(-1)).clamp(min=0.0)
    second = (margin2 + d_pos - ((o - k) ** 2).sum(-1)).clamp(min=0.0)
    return (first + second).mean()
