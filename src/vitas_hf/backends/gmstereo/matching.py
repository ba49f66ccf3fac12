"""GMStereo's matching: global and local softmax correlation along rows, warping, and the 2D local correlation of
the regression refinement."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ... import hardware
from ..sampling import linear_sample

MASKED_SCORE = -1e9  # the score of a candidate that the softmax must ignore


def global_correlation_disparity(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """
    Global matching along rows: every left pixel's correlation with every right pixel of its row at or left of it
    (disparities >= 0), divided by `sqrt(C)`, softmax-normalised; the disparity is the column minus the expected
    matching column.

    Args:
        left, right: (B, C, H, W) features.

    Returns:
        (B, 1, H, W) disparity in pixels of this scale, float32.
    """
    channels, width = left.shape[1], left.shape[-1]
    with hardware.autocast_off(left):  # float32 scores: float16 cannot hold the mask's score
        scores = torch.einsum("bchx,bchy->bhxy", left.float(), right.float()) / channels**0.5  # (B, H, W_l, W_r)
    columns = torch.arange(width, dtype=torch.float32, device=left.device)
    beyond = columns.view(1, -1) > columns.view(-1, 1)  # a right column beyond the left one: negative disparity
    probabilities = F.softmax(scores.masked_fill(beyond, MASKED_SCORE), dim=-1)
    matched_column = (probabilities * columns).sum(-1)  # (B, H, W)
    return (columns - matched_column).unsqueeze(1)


def local_correlation_disparity(left: torch.Tensor, right: torch.Tensor, radius: int) -> torch.Tensor:
    """
    Local matching along rows: correlation of each left pixel with the right pixels at horizontal offsets
    `-radius..radius` (zero features, and candidates excluded from the softmax, outside the image), divided by
    `sqrt(C)`, softmax-normalised; the disparity update is minus the expected offset.

    Args:
        left, right: (B, C, H, W) features, `right` already warped by the current disparity.
        radius: search radius in pixels of this scale.

    Returns:
        (B, 1, H, W) disparity update, float32.
    """
    channels, width = left.shape[1], left.shape[-1]
    size = 2 * radius + 1
    windows = F.pad(right.float(), (radius, radius)).unfold(-1, size, 1)  # (B, C, H, W, K): column x - r + k
    with hardware.autocast_off(left):  # float32 scores, as in the global matching
        scores = torch.einsum("bchx,bchxk->bhxk", left.float(), windows) / channels**0.5
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=left.device)
    target = torch.arange(width, dtype=torch.float32, device=left.device).view(-1, 1) + offsets  # (W, K)
    outside = (target < 0) | (target >= width)
    probabilities = F.softmax(scores.masked_fill(outside, MASKED_SCORE), dim=-1)
    return -(probabilities * offsets).sum(-1).unsqueeze(1)


def sample_rows(features: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
    """
    Linear interpolation of each row at fractional columns, zeros outside the image (`grid_sample` with
    `align_corners=True` at unchanged rows).

    Args:
        features: (B, C, H, W).
        columns: (B, H, W * K) columns to sample in each row.

    Returns:
        (B, C, H, W * K).
    """
    batch, channels, height, width = features.shape
    rows = features.permute(0, 2, 1, 3).reshape(batch * height, channels, width)
    sampled = linear_sample(rows, columns.reshape(batch * height, -1))
    return sampled.reshape(batch, height, channels, -1).permute(0, 2, 1, 3)


def warp_by_disparity(right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) right features, (B, 1, H, W) disparity -> the right features at `x - disparity`, (B, C, H, W)."""
    width = right.shape[-1]
    columns = torch.arange(width, dtype=torch.float32, device=right.device) - disparity[:, 0].float()
    return sample_rows(right.float(), columns).to(right.dtype)


def local_correlation_around_disparity(
    left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor, radius: int
) -> torch.Tensor:
    """
    The regression refinement's correlation: each left pixel against the right view in a `(2r + 1)^2` window
    centred on its current match `(x - disparity, y)`, bilinear, zeros outside, divided by `sqrt(C)`.

    Args:
        left, right: (B, C, H, W) features.
        disparity: (B, 1, H, W) current disparity.
        radius: window radius r.

    Returns:
        (B, (2r + 1)^2, H, W), channel `(dy + r) * (2r + 1) + (dx + r)` for the offset (dx, dy), float32.
    """
    batch, channels, height, width = left.shape
    left, right = left.float(), right.float()
    size = 2 * radius + 1
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=left.device)
    # columns[b, y, x, k] = x - d + dx_k; the window is the same for every row offset
    columns = torch.arange(width, dtype=torch.float32, device=left.device).view(-1, 1) + offsets
    columns = (columns - disparity[:, 0].float().unsqueeze(-1)).reshape(batch, height, width * size)
    padded = F.pad(right, (0, 0, radius, radius))  # zero rows above and below
    correlations = []
    for dy in range(size):  # row offset dy - r
        windows = sample_rows(padded[:, :, dy : dy + height], columns).reshape(batch, channels, height, width, size)
        correlations.append(torch.einsum("bchx,bchxk->bkhx", left, windows))
    return torch.cat(correlations, dim=1) / channels**0.5
