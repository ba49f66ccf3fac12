"""CREStereo's adaptive group correlation: group-wise correlation in a 1x9 (1D) or 3x3 (2D) search window around the
current match, the window's points moved by learned deformable offsets at the coarse scales."""

from __future__ import annotations

import torch
import torch.nn.functional as F

NUM_GROUPS = 4
SEARCH_POINTS = 9  # points of both windows: 1x9 and 3x3


def search_window(two_dimensional: bool, device: torch.device) -> torch.Tensor:
    """The (9, 2) (x, y) offsets of the search window, row-major: 3x3 (2D) or 1x9 (1D, along rows)."""
    half_height, half_width = (1, 1) if two_dimensional else (0, 4)
    y, x = torch.meshgrid(
        torch.arange(-half_height, half_height + 1, device=device, dtype=torch.float32),
        torch.arange(-half_width, half_width + 1, device=device, dtype=torch.float32),
        indexing="ij",
    )
    return torch.stack((x, y), dim=-1).reshape(SEARCH_POINTS, 2)


def sample_bilinear(features: torch.Tensor, coordinates: torch.Tensor) -> torch.Tensor:
    """
    Bilinear sampling at pixel coordinates, zeros outside the image (`align_corners=True`).

    Args:
        features: (B, C, H, W).
        coordinates: (B, H_out, W_out, 2) (x, y) in pixels.

    Returns:
        (B, C, H_out, W_out).
    """
    height, width = features.shape[-2:]
    scale = torch.tensor([2 / (width - 1), 2 / (height - 1)], device=coordinates.device, dtype=coordinates.dtype)
    return F.grid_sample(features, coordinates * scale - 1, mode="bilinear", padding_mode="zeros", align_corners=True)


def pixel_coordinates(batch: int, height: int, width: int, device: torch.device) -> torch.Tensor:
    """(B, 2, H, W) (x, y) coordinates of every pixel."""
    y, x = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32),
        torch.arange(width, device=device, dtype=torch.float32),
        indexing="ij",
    )
    return torch.stack((x, y)).expand(batch, 2, height, width)


def _group_means(left: torch.Tensor, right_windows: torch.Tensor) -> torch.Tensor:
    """left (B, C, H, W), right_windows (B, C, K, H, W) -> (B, G K, H, W): per channel group, the mean product."""
    batch, channels, height, width = left.shape
    points = right_windows.shape[2]
    per_group = channels // NUM_GROUPS
    products = (left.unsqueeze(2) * right_windows).view(batch, NUM_GROUPS, per_group, points, height, width)
    return products.mean(2).reshape(batch, NUM_GROUPS * points, height, width)


def warped_group_correlation(
    left: torch.Tensor, right: torch.Tensor, flow: torch.Tensor, two_dimensional: bool
) -> torch.Tensor:
    """
    The 1/4-scale correlation: the right features are warped by the flow, then each left pixel is correlated with
    the warped pixels of its search window (the warped map's edge repeated beyond its border).

    Args:
        left, right: (B, C, H, W) features, C a multiple of 4 groups.
        flow: (B, 2, H, W) current (x, y) displacement from the left to the right view.
        two_dimensional: the 3x3 window, else 1x9.

    Returns:
        (B, 4 * 9, H, W), group-major.
    """
    batch, _, height, width = left.shape
    coordinates = pixel_coordinates(batch, height, width, left.device) + flow
    warped = sample_bilinear(right, coordinates.permute(0, 2, 3, 1))
    half_height, half_width = (1, 1) if two_dimensional else (0, 4)
    padded = F.pad(warped, (half_width, half_width, half_height, half_height), mode="replicate")
    groups = (batch, NUM_GROUPS, left.shape[1] // NUM_GROUPS, height, width)
    left = left.view(groups)
    correlations = [  # one window point at a time: no (B, C, 9, H, W) tensor at 1/4
        (left * padded[:, :, dy : dy + height, dx : dx + width].reshape(groups)).mean(2)
        for dy in range(2 * half_height + 1)
        for dx in range(2 * half_width + 1)
    ]
    return torch.stack(correlations, dim=2).view(batch, NUM_GROUPS * SEARCH_POINTS, height, width)


def deformable_group_correlation(
    left: torch.Tensor, right: torch.Tensor, flow: torch.Tensor, offsets: torch.Tensor, two_dimensional: bool
) -> torch.Tensor:
    """
    The coarse-scale correlation: each left pixel is correlated with the right view, sampled bilinearly (zeros
    outside) at its current match plus each search-window point moved by the pixel's learned offset.

    Args:
        left, right: (B, C, H, W) features, C a multiple of 4 groups.
        flow: (B, 2, H, W) current (x, y) displacement.
        offsets: (B, 9 * 2, H, W) the learned (x, y) offset of each window point.
        two_dimensional: the 3x3 window, else 1x9.

    Returns:
        (B, 4 * 9, H, W), group-major.
    """
    batch, channels, height, width = left.shape
    window = search_window(two_dimensional, left.device).view(1, SEARCH_POINTS, 1, 1, 2)
    offsets = offsets.view(batch, SEARCH_POINTS, 2, height, width).permute(0, 1, 3, 4, 2)
    matches = (pixel_coordinates(batch, height, width, left.device) + flow).permute(0, 2, 3, 1).unsqueeze(1)
    coordinates = (matches + window + offsets).reshape(batch, SEARCH_POINTS * height, width, 2)
    windows = sample_bilinear(right, coordinates).view(batch, channels, SEARCH_POINTS, height, width)
    return _group_means(left, windows)
