"""The Preserving Attention Fusion Module (PAFM): fuses a coarse level into the next finer one."""

from __future__ import annotations

import torch
from torch import nn
from transformers.models.dinov2.modeling_dinov2 import Dinov2DropPath

from .position import sine_position_embedding


class DANE(nn.Module):
    """
    The DANE gate of the PAFM: how much of each fine pixel's own value to keep rather than the attended coarse value.

    A spatial term from the fine queries (LayerNorm + linear, averaged over the 2x2 patch) plus a channel term from
    the coarse keys averaged over the whole map (linear, SiLU, LayerNorm, linear), through a sigmoid.
    """

    def __init__(self, head_channels: int, reduction: int):
        super().__init__()
        self.spatial_norm = nn.LayerNorm(head_channels)
        self.spatial_proj = nn.Linear(head_channels, 1, bias=False)
        reduced = head_channels // reduction
        self.channel_mlp = nn.Sequential(
            nn.Linear(head_channels, reduced, bias=False),
            nn.SiLU(),
            nn.LayerNorm(reduced),
            nn.Linear(reduced, head_channels, bias=False),
        )

    def forward(self, query: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        """query (B, N, heads, 4, d), key (B, N, heads, 1, d) -> gate (B, N, heads, 1, d) in (0, 1)."""
        spatial = self.spatial_proj(self.spatial_norm(query)).mean(dim=-2, keepdim=True)  # (B, N, heads, 1, 1)
        channel = self.channel_mlp(key.mean(dim=1, keepdim=True))  # (B, 1, heads, 1, d)
        return torch.sigmoid(spatial + channel)


class PreservingAttentionFusionModule(nn.Module):
    """
    One coarse-to-fine PAFM step (Sec. III-C), as the released code computes it.

    Each 2x2 patch of the fine map D attends to the coarse pixel F above it, the softmax running over the four fine
    pixels. With `q = Wq D`, `vq = Wqv D`, `k = Wk F`, `v = Wv F` (sine position embeddings added to D and F first),
    `x = 4 (1 - w_G) softmax(q k / sqrt(d)) v + w_G vq` with `w_G` the [`DANE`] gate, and the output is
    `D + DropPath(LayerNorm(W x))`. The paper's eq. (3) swaps the roles of the two values; the weights follow the code.

    Args:
        fine_channels: width of the fine level (also the attention width).
        coarse_channels: width of the coarse level.
        num_heads: attention heads.
        reduction: reduction of the DANE channel branch.
        drop_path: stochastic depth probability of the fused branch.
    """

    def __init__(self, fine_channels: int, coarse_channels: int, num_heads: int, reduction: int, drop_path: float):
        super().__init__()
        self.num_heads = num_heads
        self.head_channels = fine_channels // num_heads
        self.scale = self.head_channels**-0.5
        self.query = nn.Linear(fine_channels, fine_channels)
        self.query_value = nn.Linear(fine_channels, fine_channels)
        self.key = nn.Linear(coarse_channels, fine_channels)
        self.value = nn.Linear(coarse_channels, fine_channels)
        self.proj = nn.Linear(fine_channels, fine_channels)
        self.norm = nn.LayerNorm(fine_channels)
        self.dane = DANE(self.head_channels, reduction)
        self.drop_path = Dinov2DropPath(drop_path)  # stochastic depth, as the backbone's

    def forward(self, fine: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        """fine (N, C_f, H, W), coarse (N, C_c, H/2, W/2) -> fused fine map (N, C_f, H, W)."""
        batch, channels, height, width = fine.shape
        _, coarse_channels, coarse_h, coarse_w = coarse.shape
        if (height, width) != (2 * coarse_h, 2 * coarse_w):
            raise ValueError(
                f"PAFM needs a fine map twice the coarse size, got {height}x{width} and {coarse_h}x{coarse_w}"
            )
        source = fine + sine_position_embedding(height, width, channels, fine.device).to(fine.dtype)
        target = coarse + sine_position_embedding(coarse_h, coarse_w, coarse_channels, fine.device).to(fine.dtype)
        num_cells = coarse_h * coarse_w
        # (N, C, H, W) -> (N, H/2 * W/2, 4, C): the 2x2 patch under each coarse pixel, row-major inside the patch
        source = source.reshape(batch, channels, coarse_h, 2, coarse_w, 2).permute(0, 2, 4, 3, 5, 1)
        source = source.reshape(batch, num_cells, 4, channels)
        target = target.flatten(2).transpose(1, 2).unsqueeze(2)  # (N, H/2 * W/2, 1, C_c)

        def split_heads(x: torch.Tensor) -> torch.Tensor:  # (N, cells, P, C) -> (N, cells, heads, P, d)
            return x.reshape(*x.shape[:3], self.num_heads, self.head_channels).transpose(2, 3)

        query, query_value = split_heads(self.query(source)), split_heads(self.query_value(source))
        key, value = split_heads(self.key(target)), split_heads(self.value(target))
        weights = ((query @ key.transpose(-2, -1)) * self.scale).softmax(dim=-2)  # (N, cells, heads, 4, 1)
        gate = self.dane(query, key)
        fused = 4 * (1 - gate) * (weights * value) + gate * query_value  # (N, cells, heads, 4, d)
        fused = self.norm(self.proj(fused.transpose(2, 3).reshape(batch, num_cells, 4, channels)))
        fused = fused.reshape(batch, coarse_h, coarse_w, 2, 2, channels).permute(0, 5, 1, 3, 2, 4)
        fused = fused.reshape(batch, channels, height, width)
        return fine + self.drop_path(fused)


__all__ = [
    "DANE",
    "PreservingAttentionFusionModule",
]
