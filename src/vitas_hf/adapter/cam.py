"""The Cross-Attention Module (CAM): GMStereo-style window self- and cross-attention between the two views."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .position import sine_position_embedding

SHIFTED_WINDOW_MASK_VALUE = -100.0


def _window_regions(length: int, window: int) -> torch.Tensor:
    """Swin region id (0, 1, 2) of each position along one axis after a cyclic shift by half a window."""
    shift = window // 2
    region = torch.zeros(length, dtype=torch.long)
    if shift > 0:
        region[length - window : length - shift] = 1
        region[length - shift :] = 2
    return region


def shifted_window_mask(
    height: int, width: int, window_height: int, window_width: int, device: torch.device
) -> torch.Tensor:
    """
    Additive Swin mask for attention inside shifted windows: 0 within a region, -100 across regions.

    Returns:
        (num_windows, window_height * window_width, window_height * window_width), windows in row-major order.
    """
    region = _window_regions(height, window_height)[:, None] * 3 + _window_regions(width, window_width)[None, :]
    region = region.view(height // window_height, window_height, width // window_width, window_width)
    region = region.permute(0, 2, 1, 3).reshape(-1, window_height * window_width)
    mask = (region[:, :, None] != region[:, None, :]).float() * SHIFTED_WINDOW_MASK_VALUE
    return mask.to(device)


def window_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    window_height: int,
    window_width: int,
    shift: bool,
) -> torch.Tensor:
    """
    Single-head attention inside non-overlapping windows, optionally shifted by half a window (Swin).

    A window of height 1 attends along image rows only (the CAM's 1D cross-attention).

    Args:
        query, key, value: (N, H, W, C).

    Returns:
        (N, H, W, C).
    """
    batch, height, width, channels = query.shape
    shift_h, shift_w = (window_height // 2, window_width // 2) if shift else (0, 0)
    if shift_h or shift_w:
        query, key, value = (torch.roll(t, shifts=(-shift_h, -shift_w), dims=(1, 2)) for t in (query, key, value))

    rows, cols = height // window_height, width // window_width

    def to_windows(t: torch.Tensor) -> torch.Tensor:  # (N, H, W, C) -> (N, rows * cols, window pixels, C)
        t = t.reshape(batch, rows, window_height, cols, window_width, channels).transpose(2, 3)
        return t.reshape(batch, rows * cols, window_height * window_width, channels)

    mask = None
    if shift_h or shift_w:
        mask = shifted_window_mask(height, width, window_height, window_width, query.device).to(query.dtype)
    out = F.scaled_dot_product_attention(to_windows(query), to_windows(key), to_windows(value), attn_mask=mask)
    out = out.reshape(batch, rows, cols, window_height, window_width, channels).transpose(2, 3)
    out = out.reshape(batch, height, width, channels)
    if shift_h or shift_w:
        out = torch.roll(out, shifts=(shift_h, shift_w), dims=(1, 2))
    return out


class CAMAttention(nn.Module):
    """Single-head window attention, then a bias-free merge projection and LayerNorm: the attention message."""

    def __init__(self, channels: int):
        super().__init__()
        self.query = nn.Linear(channels, channels, bias=False)
        self.key = nn.Linear(channels, channels, bias=False)
        self.value = nn.Linear(channels, channels, bias=False)
        self.merge = nn.Linear(channels, channels, bias=False)
        self.norm = nn.LayerNorm(channels)

    def forward(
        self, source: torch.Tensor, target: torch.Tensor, window_height: int, window_width: int, shift: bool
    ) -> torch.Tensor:
        """(N, H, W, C) queries from `source`, keys and values from `target` -> (N, H, W, C) message."""
        message = window_attention(
            self.query(source), self.key(target), self.value(target), window_height, window_width, shift
        )
        return self.norm(self.merge(message))


class CAMBlock(nn.Module):
    """
    One CAM block: self-attention in 2D windows, then cross-attention to the other view in 1D windows along each row,
    whose message is fused with the feature by an FFN on their concatenation.
    """

    def __init__(self, channels: int, ffn_expansion: int):
        super().__init__()
        self.self_attention = CAMAttention(channels)
        self.cross_attention = CAMAttention(channels)
        hidden = 2 * channels * ffn_expansion
        self.ffn = nn.Sequential(
            nn.Linear(2 * channels, hidden, bias=False), nn.GELU(), nn.Linear(hidden, channels, bias=False)
        )
        self.ffn_norm = nn.LayerNorm(channels)

    def forward(self, features: torch.Tensor, other_view: torch.Tensor, num_splits: int, shift: bool) -> torch.Tensor:
        """(N, H, W, C) features of one view and the other view's features entering the block -> (N, H, W, C)."""
        _, height, width, _ = features.shape
        window_h, window_w = height // num_splits, width // num_splits
        features = features + self.self_attention(features, features, window_h, window_w, shift)
        message = self.cross_attention(features, other_view, 1, window_w, shift)
        return features + self.ffn_norm(self.ffn(torch.cat((features, message), dim=-1)))


def swap_views(features: torch.Tensor) -> torch.Tensor:
    """(2B, ...) with the left views first -> the same with the right views first."""
    left, right = features.chunk(2, dim=0)
    return torch.cat((right, left), dim=0)


class CrossAttentionModule(nn.Module):
    """
    The CAM of one pyramid level (Sec. III-D): a sine position embedding added inside each window, then `num_layers`
    blocks of which the odd ones shift their windows by half a window. Each view attends to the other.

    Args:
        channels: feature width of this level.
        num_splits: windows per axis.
        num_layers: number of [`CAMBlock`]s.
        ffn_expansion: FFN expansion of each block.
    """

    def __init__(self, channels: int, num_splits: int, num_layers: int, ffn_expansion: int):
        super().__init__()
        self.num_splits = num_splits
        self.layers = nn.ModuleList([CAMBlock(channels, ffn_expansion) for _ in range(num_layers)])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(2B, C, H, W), left views first -> (2B, C, H, W)."""
        _, channels, height, width = features.shape
        k = self.num_splits
        if height % k or width % k:
            raise ValueError(f"a {height}x{width} CAM level does not split into {k}x{k} windows")
        position = sine_position_embedding(height // k, width // k, channels, features.device)
        features = features + position.to(features.dtype).repeat(1, k, k)
        features = features.permute(0, 2, 3, 1)  # (2B, H, W, C)
        for index, layer in enumerate(self.layers):
            shift = k > 1 and index % 2 == 1
            features = layer(features, swap_views(features), k, shift)
        return features.permute(0, 3, 1, 2).contiguous()
