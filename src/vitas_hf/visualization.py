"""Colour pictures of disparity maps."""

from __future__ import annotations

import cv2
import numpy as np
import PIL.Image
import torch

COLORMAPS = {
    "turbo": cv2.COLORMAP_TURBO,
    "inferno": cv2.COLORMAP_INFERNO,
    "magma": cv2.COLORMAP_MAGMA,
    "viridis": cv2.COLORMAP_VIRIDIS,
    "jet": cv2.COLORMAP_JET,
}
"""Colour scales by name; each runs from its low end at disparity 0 to its high end at `max_disparity`."""

DEFAULT_COLORMAP = "turbo"
MAX_DISPARITY_PERCENTILE = 99.0


def colorize_disparity(
    disparity: torch.Tensor | np.ndarray,
    max_disparity: float | None = None,
    colormap: str = DEFAULT_COLORMAP,
) -> PIL.Image.Image:
    """
    Renders a disparity map with a colour scale: 0 px at the scale's low end (dark blue for `"turbo"`), `max_disparity`
    and above at its high end (dark red for `"turbo"`), linear in between. Near objects (large disparity) are warm.

    Args:
        disparity (`torch.Tensor` or `np.ndarray` of shape (H, W)): disparity in pixels.
        max_disparity (`float`, *optional*): the disparity at the top of the scale. Defaults to the 99th percentile
            of the valid pixels, so that a few outliers do not wash the picture out.
        colormap (`str`, *optional*, defaults to `"turbo"`): one of `COLORMAPS` (OpenCV's colour maps).

    Returns:
        An RGB `PIL.Image.Image` of size (W, H). Invalid pixels (not finite, zero or negative) are black.
    """
    if colormap not in COLORMAPS:
        raise ValueError(f"Unknown colormap {colormap!r}; choose one of {sorted(COLORMAPS)}")
    if isinstance(disparity, torch.Tensor):
        disparity = disparity.detach().float().cpu().numpy()
    disparity = np.asarray(disparity, dtype=np.float32)
    if disparity.ndim != 2:
        raise ValueError(f"colorize_disparity expects a (H, W) disparity map, got shape {disparity.shape}")

    valid = np.isfinite(disparity) & (disparity > 0)
    if max_disparity is None:
        max_disparity = float(np.percentile(disparity[valid], MAX_DISPARITY_PERCENTILE)) if valid.any() else 1.0
    if not max_disparity > 0:
        raise ValueError(f"max_disparity must be positive, got {max_disparity}")

    levels = np.round(np.clip(np.where(valid, disparity, 0) / max_disparity, 0, 1) * 255).astype(np.uint8)
    colours = cv2.cvtColor(cv2.applyColorMap(levels, COLORMAPS[colormap]), cv2.COLOR_BGR2RGB)
    colours[~valid] = 0
    return PIL.Image.fromarray(colours)


__all__ = ["COLORMAPS", "DEFAULT_COLORMAP", "colorize_disparity"]
