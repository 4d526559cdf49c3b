"""NetVLAD aggregation layer, identical in parameters and arithmetic to the official SphereVLAD(++) layer.

Local features [B, D, H, W] are L2-normalised over D, softly assigned to K clusters by a 1x1 convolution
with bias and a softmax over clusters, their residuals to the learnt centroids are summed per cluster,
intra-normalised, flattened and L2-normalised: a K*D unit vector.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def l2_normalize(x: torch.Tensor, dim: int, eps: float = 1e-12) -> torch.Tensor:
    """F.normalize(x, p=2, dim=dim): x / max(||x||, eps), as one sum of squares (F.normalize's norm kernel is
    much slower, forward and backward, when `dim` is not the innermost dimension). The sum is clamped before the
    root, so the gradient stays finite where x is 0."""
    return x / (x * x).sum(dim, keepdim=True).clamp_min(eps * eps).sqrt()


class NetVLAD(nn.Module):
    """NetVLAD with parameters `centroids` (K, D), `conv.weight` (K, D, 1, 1), `conv.bias` (K,)."""

    def __init__(self, num_clusters: int = 32, dim: int = 16, alpha: float = 100.0, normalize_input: bool = True):
        super().__init__()
        self.num_clusters = num_clusters
        self.dim = dim
        self.alpha = alpha
        self.normalize_input = normalize_input
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=(1, 1), bias=True)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official initialisation: weight = 2 alpha c, bias = -alpha ||c|| (from the current centroids)."""
        with torch.no_grad():
            self.conv.weight.copy_((2.0 * self.alpha * self.centroids).unsqueeze(-1).unsqueeze(-1))
            self.conv.bias.copy_(-self.alpha * self.centroids.norm(dim=1))

    def _assign(self, x: torch.Tensor) -> torch.Tensor:
        """Softmax over clusters of the (normalised) features x, with weights below e^-50 of the largest set to 0.

        With alpha = 100 most weights underflow towards denormal floats, which CPUs multiply up to 100x slower
        than normal ones; weights that small (< 1e-21 of the largest) change no float32 result.
        """
        logits = self.conv(x).view(x.size(0), self.num_clusters, -1)
        weights = torch.exp(torch.clamp_min(logits - logits.amax(dim=1, keepdim=True), -50.0))
        weights = F.threshold(weights, 1e-20, 0.0)
        return weights / weights.sum(dim=1, keepdim=True)

    def soft_assignments(self, x: torch.Tensor) -> torch.Tensor:
        """Soft assignment of every local feature to every cluster: [B, K, H*W], sums to 1 over K."""
        if self.normalize_input:
            x = l2_normalize(x, 1)
        return self._assign(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, D, H, W] local features -> [B, K*D] unit descriptors."""
        if self.normalize_input:
            x = l2_normalize(x, 1)
        n, c = x.size(0), x.size(1)
        soft_assign = self._assign(x)
        x_flat = x.view(n, c, -1)
        # sum_i a_ki (x_i - c_k) = (A X^T)_k - (sum_i a_ki) c_k: same value as the official broadcast, less memory
        vlad = torch.bmm(soft_assign, x_flat.transpose(1, 2)) - soft_assign.sum(dim=2).unsqueeze(2) * self.centroids
        vlad = l2_normalize(vlad, 2)
        vlad = vlad.reshape(n, -1)
        return l2_normalize(vlad, 1)
