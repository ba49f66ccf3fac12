"""
Which disparities to trust: the left-right consistency check.

The right view's disparity comes from the same model by the flip-and-swap pass: mirrored, the right view is a left
view whose matches lie to its left, so `model(flip(right), flip(left))` mirrored back is the right view's disparity
(the pipeline runs both passes as one batch, `lr_check=`). A left pixel `x` with disparity `d` is kept when its match
`x - d` lies inside the right image and the right view's disparity there agrees with `d` within a threshold.
"""

from __future__ import annotations

import numpy as np
import PIL.Image
import PIL.ImageOps
import torch

from .disparity import valid_disparity_mask

DEFAULT_LR_THRESHOLD = 1.0
"""Pixels; the usual threshold of the left-right check (not tuned on any data here)."""


def flip_view(view: PIL.Image.Image | np.ndarray | torch.Tensor) -> PIL.Image.Image | np.ndarray | torch.Tensor:
    """A view mirrored left to right: a PIL image, a (H, W[, C]) array or a (H, W) / (C, H, W) tensor."""
    if isinstance(view, PIL.Image.Image):
        return PIL.ImageOps.mirror(view)
    if isinstance(view, np.ndarray):
        return np.ascontiguousarray(view[:, ::-1])
    return view.flip(-1)


def left_right_consistency(
    left_disparity: torch.Tensor, right_disparity: torch.Tensor, threshold: float = DEFAULT_LR_THRESHOLD
) -> torch.Tensor:
    """
    The pixels of the left view whose disparity the right view confirms.

    Args:
        left_disparity, right_disparity: (..., H, W) disparity in pixels of the left and of the right view.
        threshold: largest |d_left(x) - d_right(x - d_left(x))| kept, in pixels (the right disparity is
            interpolated linearly at `x - d_left(x)`).

    Returns:
        (..., H, W) bool: True where the left disparity is finite and positive, its match falls inside the right
        image, and the two disparities agree within `threshold`.
    """
    if left_disparity.shape != right_disparity.shape:
        raise ValueError(f"disparity maps of shapes {tuple(left_disparity.shape)} and {tuple(right_disparity.shape)}")
    if not threshold > 0:  # with 0 only bit-equal disparities would agree: nearly no pixel passes
        raise ValueError(f"the left-right threshold must be a positive number of pixels, got {threshold}")
    width = left_disparity.shape[-1]
    columns = torch.arange(width, dtype=left_disparity.dtype, device=left_disparity.device)
    finite = valid_disparity_mask(left_disparity)
    match = columns - torch.where(finite, left_disparity, 0.0)
    inside = finite & (match >= 0) & (match <= width - 1)
    match = match.clamp(0, width - 1)
    below = match.floor().long()
    above = (below + 1).clamp(max=width - 1)
    weight = match - below
    right = torch.nan_to_num(right_disparity, nan=-1e9, posinf=-1e9, neginf=-1e9)
    sampled = (1 - weight) * right.gather(-1, below) + weight * right.gather(-1, above)
    return inside & ((left_disparity - sampled).abs() <= threshold)


__all__ = ["DEFAULT_LR_THRESHOLD", "flip_view", "left_right_consistency"]
