"""GMStereo's matching: global and local softmax correlation along rows, warping, and the 2D local correlation of
the regression refinement."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ... import hardware
from ...interpolation import resize_bilinear
from ..base import warm_start_at
from ..confidence import CONFIDENCE_RADIUS
from ..sampling import linear_sample

MASKED_SCORE = -1e9  # the score of a candidate that the softmax must ignore
MATCHING_WINDOW = 4
"""The local matching's search radius, in pixels of the 1/4 scale, for [`matching_confidence`]: candidates at
`-MATCHING_WINDOW..MATCHING_WINDOW` around the predicted disparity compete in its softmax."""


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


def local_matching_probabilities(left: torch.Tensor, right: torch.Tensor, radius: int) -> torch.Tensor:
    """
    Local matching along rows: correlation of each left pixel with the right pixels at horizontal offsets
    `-radius..radius` (zero features, and candidates excluded from the softmax, outside the image), divided by
    `sqrt(C)`, softmax-normalised.

    Args:
        left, right: (B, C, H, W) features, `right` already warped by the current disparity.
        radius: search radius in pixels of this scale.

    Returns:
        (B, H, W, 2 * radius + 1) float32, the probability of each offset, `-radius` first.
    """
    channels, width = left.shape[1], left.shape[-1]
    size = 2 * radius + 1
    windows = F.pad(right.float(), (radius, radius)).unfold(-1, size, 1)  # (B, C, H, W, K): column x - r + k
    with hardware.autocast_off(left):  # float32 scores, as in the global matching
        scores = torch.einsum("bchx,bchxk->bhxk", left.float(), windows) / channels**0.5
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=left.device)
    target = torch.arange(width, dtype=torch.float32, device=left.device).view(-1, 1) + offsets  # (W, K)
    outside = (target < 0) | (target >= width)
    return F.softmax(scores.masked_fill(outside, MASKED_SCORE), dim=-1)


def local_correlation_disparity(left: torch.Tensor, right: torch.Tensor, radius: int) -> torch.Tensor:
    """
    The disparity update of the local matching ([`local_matching_probabilities`]): minus the expected offset.

    Args:
        left, right: (B, C, H, W) features, `right` already warped by the current disparity.
        radius: search radius in pixels of this scale.

    Returns:
        (B, 1, H, W) disparity update, float32.
    """
    probabilities = local_matching_probabilities(left, right, radius)
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=left.device)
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


def matching_confidence(
    left: torch.Tensor,
    right: torch.Tensor,
    disparity: torch.Tensor,
    radius: float = CONFIDENCE_RADIUS,
    window: int = MATCHING_WINDOW,
) -> torch.Tensor:
    """
    [`~vitas_hf.backends.confidence.volume_confidence`]'s mass for a back end without a disparity volume: the left features are matched against
    the right ones warped by the final disparity at offsets `-window..window` (a softmax over the scaled dot
    products, [`local_matching_probabilities`]), and the mass within `radius` of offset 0 (the estimate itself) is
    upsampled bilinearly to full resolution.

    Args:
        left, right: (B, C, h, w) matching features of the two views at the working scale.
        disparity: (B, H, W) final disparity in full-resolution pixels.
        radius: half-width of the band in working-scale pixels.
        window: the search radius in working-scale pixels.

    Returns:
        (B, H, W) float32 in [0, 1].
    """
    working = warm_start_at(disparity, left.shape[-2:])
    probabilities = local_matching_probabilities(left, warp_by_disparity(right, working), window)
    offsets = torch.arange(-window, window + 1, device=left.device).abs()
    near = (offsets <= radius).to(probabilities.dtype)
    mass = (probabilities * near).sum(-1, keepdim=True).permute(0, 3, 1, 2)  # (B, 1, h, w)
    return resize_bilinear(mass, disparity.shape[-2:])[:, 0].clamp(0, 1)
