"""Sampling of feature maps at fractional positions, shared by the back ends (IGEV's geometry lookup, GMStereo's
warping and local correlation)."""

from __future__ import annotations

import torch


def linear_sample(values: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """
    Linear interpolation along the last axis with zeros outside it (`grid_sample` with `align_corners=True` and
    zero padding, in one dimension).

    Args:
        values: (N, C, L).
        positions: (N, K) fractional indices.

    Returns:
        (N, C, K).
    """
    length = values.shape[-1]
    left = positions.floor()
    frac = (positions - left).unsqueeze(1).to(values.dtype)
    left = left.long()

    def gather(index: torch.Tensor) -> torch.Tensor:
        inside = ((index >= 0) & (index < length)).unsqueeze(1)
        picked = values.gather(-1, index.clamp(0, length - 1).unsqueeze(1).expand(-1, values.shape[1], -1))
        return picked * inside

    return gather(left) * (1 - frac) + gather(left + 1) * frac


__all__ = ["linear_sample"]
