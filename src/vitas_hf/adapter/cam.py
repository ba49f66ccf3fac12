"""The Cross-Attention Module (CAM): GMStereo-style window self- and cross-attention between the two views."""

from __future__ import annotations

import torch
from torch import nn

from ..attention import scaled_dot_product_attention
from .position import sine_position_embedding
from .pyramid import split_views

SHIFTED_WINDOW_MASK_VALUE = -100.0


def _window_regions(length: int, window: int, device: torch.device) -> torch.Tensor:
    """Swin region id (0, 1, 2) of each position along one axis after a cyclic shift by half a window."""
    shift = window // 2
    positions = torch.arange(length, device=device)
    if shift == 0:
        return torch.zeros_like(positions)
    return (positions >= length - window).long() + (positions >= length - shift).long()


def shifted_window_mask(height: int, width: int, rows: int, cols: int, device: torch.device) -> torch.Tensor:
    """
    Additive Swin mask for attention inside shifted windows, `rows` x `cols` windows over a `height` x `width` map:
    0 within a region, -100 across regions. Built on `device` from the sizes alone, so an exported graph computes
    it for whatever size it runs at.

    Returns:
        (rows * cols, window pixels, window pixels), windows in row-major order.
    """
    window_height, window_width = height // rows, width // cols
    region = (
        _window_regions(height, window_height, device)[:, None] * 3
        + _window_regions(width, window_width, device)[None, :]
    )
    region = region.view(rows, window_height, cols, window_width)
    region = region.permute(0, 2, 1, 3).reshape(rows * cols, window_height * window_width)
    return (region[:, :, None] != region[:, None, :]).float() * SHIFTED_WINDOW_MASK_VALUE


def cyclic_shift(x: torch.Tensor, shift_h: int, shift_w: int) -> torch.Tensor:
    """
    `torch.roll(x, shifts=(-shift_h, -shift_w), dims=(1, 2))` for shifts in `[0, size]`, as two gathers: ONNX has no
    roll whose shifts are known only at run time, and slices `shift` rows long would make `torch.export` specialise
    the graph to the traced shift wherever that is 1.
    """

    def shifted(size: int, shift: int) -> torch.Tensor:  # (i + shift) mod size, without a modulo by a symbolic size
        index = torch.arange(size, device=x.device) + shift
        return torch.where(index < size, index, index - size)

    return x.index_select(1, shifted(x.shape[1], shift_h)).index_select(2, shifted(x.shape[2], shift_w))


def _last_window_mask(
    window_height: int, window_width: int, shift_h: int, shift_w: int, last_row: bool, last_col: bool, device
) -> torch.Tensor:
    """
    The additive Swin mask of a window in the last row and/or the last column of the cyclically shifted map (the
    others hold one region and need none): 0 within a region, -100 across regions, the last `shift` rows (columns) of
    the window being those that came round from the other border. The windows of `shifted_window_mask` in that
    position, built alone.

    Returns:
        (window pixels, window pixels).
    """
    rows = (torch.arange(window_height, device=device) >= window_height - shift_h).long() * last_row
    cols = (torch.arange(window_width, device=device) >= window_width - shift_w).long() * last_col
    region = (rows[:, None] * 2 + cols[None, :]).reshape(window_height * window_width)
    return (region[:, None] != region[None, :]).float() * SHIFTED_WINDOW_MASK_VALUE


def _shifted_window_attention(
    windows: tuple[torch.Tensor, torch.Tensor, torch.Tensor], window_size: tuple[int, int], shift: tuple[int, int]
) -> torch.Tensor:
    """
    Attention inside the windows of a cyclically shifted map with the Swin mask, windows given as (N, rows, cols,
    window pixels, C) query, key and value.

    The windows of one position class (inside, last column, last row, corner) share one mask, so each class is one
    `scaled_dot_product_attention` call with one broadcast (1, 1, P, P) mask, or none inside: the fused kernels run,
    and memory grows with the window rather than with a P x P mask and P x P scores for every window.
    """
    query = windows[0]
    rows, cols = query.shape[1:3]
    row_classes = [(slice(0, rows - 1), False), (slice(rows - 1, rows), True)] if shift[0] else [(slice(None), False)]
    col_classes = [(slice(0, cols - 1), False), (slice(cols - 1, cols), True)] if shift[1] else [(slice(None), False)]
    out_rows = []
    for row_slice, last_row in row_classes:
        out_cols = []
        for col_slice, last_col in col_classes:
            part = [t[:, row_slice, col_slice] for t in windows]
            mask = None
            if last_row or last_col:
                mask = _last_window_mask(*window_size, *shift, last_row, last_col, query.device)
                mask = mask.to(query.dtype)[None, None]
            out = scaled_dot_product_attention(*(t.flatten(1, 2) for t in part), attn_mask=mask)
            out_cols.append(out.view(part[0].shape))
        out_rows.append(torch.cat(out_cols, dim=2) if len(out_cols) > 1 else out_cols[0])
    return torch.cat(out_rows, dim=1) if len(out_rows) > 1 else out_rows[0]


def window_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    rows: int,
    cols: int,
    shift: bool,
) -> torch.Tensor:
    """
    Single-head attention inside `rows` x `cols` non-overlapping windows, optionally shifted by half a window (Swin).

    As many rows of windows as image rows attend along image rows only (the CAM's 1D cross-attention). The windows
    are given by their counts rather than their sizes so that, under `torch.export`, every reshape is `count *
    (size // count)`, which the symbolic shapes prove from the divisibility the CAM checks.

    Args:
        query, key, value: (N, H, W, C), H divisible by `rows` and W by `cols`.

    Returns:
        (N, H, W, C).
    """
    batch, height, width, channels = query.shape
    window_height, window_width = height // rows, width // cols
    shift_h, shift_w = (window_height // 2, window_width // 2) if shift else (0, 0)
    if shift_h or shift_w:
        query, key, value = (cyclic_shift(t, shift_h, shift_w) for t in (query, key, value))

    def to_windows(t: torch.Tensor) -> torch.Tensor:  # (N, H, W, C) -> (N, rows, cols, window pixels, C)
        t = t.reshape(batch, rows, window_height, cols, window_width, channels).transpose(2, 3)
        return t.reshape(batch, rows, cols, window_height * window_width, channels)

    windows = (to_windows(query), to_windows(key), to_windows(value))
    if shift_h or shift_w:
        out = _shifted_window_attention(windows, (window_height, window_width), (shift_h, shift_w))
    else:
        out = scaled_dot_product_attention(*(t.flatten(1, 2) for t in windows))
    out = out.reshape(batch, rows, cols, window_height, window_width, channels).transpose(2, 3)
    out = out.reshape(batch, height, width, channels)
    if shift_h or shift_w:
        out = cyclic_shift(out, height - shift_h, width - shift_w)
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

    def forward(self, source: torch.Tensor, target: torch.Tensor, rows: int, cols: int, shift: bool) -> torch.Tensor:
        """(N, H, W, C) queries from `source`, keys and values from `target`, in `rows` x `cols` windows."""
        message = window_attention(self.query(source), self.key(target), self.value(target), rows, cols, shift)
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
        height = features.shape[1]
        features = features + self.self_attention(features, features, num_splits, num_splits, shift)
        message = self.cross_attention(features, other_view, height, num_splits, shift)
        return features + self.ffn_norm(self.ffn(torch.cat((features, message), dim=-1)))


def swap_views(features: torch.Tensor) -> torch.Tensor:
    """(2B, ...) with the left views first -> the same with the right views first."""
    left, right = split_views(features)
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
        """
        (2B, C, H, W), left views first -> (2B, C, H, W). H and W split into `num_splits` whole windows: the model
        checks its inputs against `config.padding_multiple`, which the config checks against the window counts.
        """
        _, channels, height, width = features.shape
        k = self.num_splits
        position = sine_position_embedding(height // k, width // k, channels, features.device)
        features = features + position.to(features.dtype).repeat(1, k, k)
        features = features.permute(0, 2, 3, 1)  # (2B, H, W, C)
        for index, layer in enumerate(self.layers):
            shift = k > 1 and index % 2 == 1
            features = layer(features, swap_views(features), k, shift)
        return features.permute(0, 3, 1, 2).contiguous()


__all__ = [
    "SHIFTED_WINDOW_MASK_VALUE",
    "CAMAttention",
    "CAMBlock",
    "CrossAttentionModule",
    "cyclic_shift",
    "shifted_window_mask",
    "swap_views",
    "window_attention",
]
