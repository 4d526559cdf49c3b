"""Spatial self-attention of SphereVLAD++ (SAGAN style, as the official `Spatial_Attn`).

F' = F + gamma * V softmax(Q^T K)^T with 1x1 convolutions Q, K, V; no 1/sqrt(d) scaling; gamma starts at 0
so an untrained block is the identity.
"""

from __future__ import annotations

import torch
from torch import nn


def attention_channels(in_dim: int) -> int:
    """Query/key width the official code picks: in_dim/2 for 16, 2*in_dim for 64, else in_dim/8."""
    if in_dim == 16:
        return in_dim // 2
    if in_dim == 64:
        return in_dim * 2
    return max(in_dim // 8, 1)


class SpatialAttention(nn.Module):
    """Self-attention over the H*W positions of [B, C, H, W] features; parameters as the official layer."""

    def __init__(self, in_dim: int = 16):
        super().__init__()
        qk = attention_channels(in_dim)
        self.query_conv = nn.Conv2d(in_dim, qk, kernel_size=1)
        self.key_conv = nn.Conv2d(in_dim, qk, kernel_size=1)
        self.value_conv = nn.Conv2d(in_dim, in_dim, kernel_size=1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def attention_map(self, x: torch.Tensor) -> torch.Tensor:
        """Attention weights [B, N, N] (row i: how position i attends to every position j)."""
        b, _, h, w = x.shape
        query = self.query_conv(x).view(b, -1, h * w).permute(0, 2, 1)
        key = self.key_conv(x).view(b, -1, h * w)
        return torch.softmax(torch.bmm(query, key), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] -> [B, C, H, W] (the official layer also returns the map; use `attention_map` for it).

        Computed one sample at a time, so each N x N map stays in the CPU's cache between its three passes.
        """
        b, c, h, w = x.shape
        query = self.query_conv(x).view(b, -1, h * w).permute(0, 2, 1)
        key = self.key_conv(x).view(b, -1, h * w)
        value = self.value_conv(x).view(b, -1, h * w)
        if torch.is_grad_enabled():
            # unbind / stack: the backward of indexing x[i] is a zero tensor of x's full size per sample
            qs, ks, vs = query.unbind(0), key.unbind(0), value.unbind(0)
            outs: list[torch.Tensor] = []
            for i in range(b):
                outs.append(torch.mm(vs[i], torch.softmax(torch.mm(qs[i], ks[i]), dim=-1).t()))
            return self.gamma * torch.stack(outs).view(b, c, h, w) + x
        out = torch.empty_like(value)  # without autograd, writing in place is faster (TorchScript: twice)
        for i in range(b):
            attention = torch.softmax(torch.mm(query[i], key[i]), dim=-1)
            out[i] = torch.mm(value[i], attention.t())
        return self.gamma * out.view(b, c, h, w) + x
