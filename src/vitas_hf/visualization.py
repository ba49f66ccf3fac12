"""Colour pictures of disparity maps, error maps, and a side-by-side panel to judge a prediction at a glance."""

from __future__ import annotations

import cv2
import numpy as np
import PIL.Image
import torch

from .disparity import valid_disparity_mask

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


def disparity_scale(disparity: torch.Tensor | np.ndarray) -> float:
    """The top of [`colorize_disparity`]'s default scale: the 99th percentile of the valid pixels (1 when none are)."""
    if isinstance(disparity, torch.Tensor):
        disparity = disparity.detach().float().cpu().numpy()
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = valid_disparity_mask(disparity)
    return float(np.percentile(disparity[valid], MAX_DISPARITY_PERCENTILE)) if valid.any() else 1.0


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

    valid = valid_disparity_mask(disparity)
    if max_disparity is None:
        max_disparity = disparity_scale(disparity)
    if not max_disparity > 0:
        raise ValueError(f"max_disparity must be positive, got {max_disparity}")

    levels = np.round(np.clip(np.where(valid, disparity, 0) / max_disparity, 0, 1) * 255).astype(np.uint8)
    colours = cv2.cvtColor(cv2.applyColorMap(levels, COLORMAPS[colormap]), cv2.COLOR_BGR2RGB)
    colours[~valid] = 0
    return PIL.Image.fromarray(colours)


def colorize_error(
    error: torch.Tensor | np.ndarray, max_error: float = 8.0, valid: np.ndarray | None = None
) -> PIL.Image.Image:
    """
    Renders an absolute disparity error map (pixels): black at 0, through red and yellow, white at `max_error`
    and above (OpenCV's "hot" scale). Pixels outside `valid` (and non-finite errors) are dark blue.

    Returns:
        An RGB `PIL.Image.Image` of size (W, H).
    """
    error = np.asarray(error.detach().float().cpu() if isinstance(error, torch.Tensor) else error, dtype=np.float32)
    if error.ndim != 2:
        raise ValueError(f"colorize_error expects a (H, W) error map, got shape {error.shape}")
    shown = np.isfinite(error) if valid is None else np.isfinite(error) & valid
    levels = np.round(np.clip(np.where(shown, error, 0) / max_error, 0, 1) * 255).astype(np.uint8)
    colours = cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_HOT), cv2.COLOR_BGR2RGB)
    colours[~shown] = (0, 0, 96)
    return PIL.Image.fromarray(colours)


def comparison_panel(
    left: np.ndarray | PIL.Image.Image,
    prediction: np.ndarray,
    ground_truth: np.ndarray | None = None,
    title: str | None = None,
    max_error: float = 8.0,
) -> PIL.Image.Image:
    """
    One picture to judge a prediction: the left view, the ground truth, the prediction (both on the same colour
    scale) and the error map side by side in a 2 x 2 grid, each captioned; without ground truth, left view and
    prediction only.

    Args:
        left: (H, W, 3) uint8 RGB left view.
        prediction: (H, W) predicted disparity in pixels.
        ground_truth: (H, W) ground-truth disparity, non-finite or <= 0 where unknown.
        title: a line printed above the grid (for example the scores).
        max_error: the error at the top of the error map's scale, in pixels.
    """
    left = np.asarray(left.convert("RGB") if isinstance(left, PIL.Image.Image) else left, dtype=np.uint8)
    prediction = np.asarray(prediction, dtype=np.float32)
    if left.shape[:2] != prediction.shape:
        raise ValueError(f"left view {left.shape[:2]} and prediction {prediction.shape} differ in size")
    tiles = [(left, "left view")]
    if ground_truth is None:
        tiles.append((np.asarray(colorize_disparity(prediction)), "prediction"))
    else:
        ground_truth = np.asarray(ground_truth, dtype=np.float32)
        if ground_truth.shape != prediction.shape:
            raise ValueError(f"ground truth {ground_truth.shape} and prediction {prediction.shape} differ in size")
        valid = valid_disparity_mask(ground_truth)
        scale = float(np.percentile(ground_truth[valid], MAX_DISPARITY_PERCENTILE)) if valid.any() else None
        error = np.abs(prediction - np.where(valid, ground_truth, 0))
        tiles += [
            (np.asarray(colorize_disparity(np.where(valid, ground_truth, 0), scale)), "ground truth"),
            (np.asarray(colorize_disparity(prediction, scale)), "prediction"),
            (np.asarray(colorize_error(error, max_error, valid)), f"|error|, white >= {max_error:g} px"),
        ]
    captioned = [_captioned(tile, caption) for tile, caption in tiles]
    rows = [np.concatenate(captioned[i : i + 2], axis=1) for i in range(0, len(captioned), 2)]
    grid = np.concatenate(rows, axis=0)
    if title:
        grid = _captioned(grid, title)
    return PIL.Image.fromarray(grid)


def add_color_bar(
    image: PIL.Image.Image, max_value: float, colormap: str = DEFAULT_COLORMAP, unit: str = "px"
) -> PIL.Image.Image:
    """
    `image` (a map coloured by [`colorize_disparity`] up to `max_value`) with its colour scale on the right: a
    vertical bar from `max_value` (its top, an eighth of the height down, below where image viewers put their
    buttons) to 0 (the bottom), labelled in `unit` at the top, the middle and the bottom.
    """
    if colormap not in COLORMAPS:
        raise ValueError(f"Unknown colormap {colormap!r}; choose one of {sorted(COLORMAPS)}")
    height, top = image.height, image.height // 8
    levels = np.linspace(255, 0, height - top).round().astype(np.uint8)[:, None].repeat(24, axis=1)
    panel = np.full((height, 120, 3), 255, dtype=np.uint8)
    panel[top:, 8:32] = cv2.cvtColor(cv2.applyColorMap(levels, COLORMAPS[colormap]), cv2.COLOR_BGR2RGB)
    for value, y in ((max_value, top + 10), (max_value / 2, (top + height) // 2 + 5), (0, height - 4)):
        cv2.putText(panel, f"{value:.3g} {unit}", (36, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return PIL.Image.fromarray(np.concatenate([np.asarray(image.convert("RGB")), panel], axis=1))


def _captioned(image: np.ndarray, caption: str) -> np.ndarray:
    """`image` with a white band on top holding `caption` in black."""
    band = np.full((28, image.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(band, caption, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, image], axis=0)


__all__ = [
    "COLORMAPS",
    "DEFAULT_COLORMAP",
    "add_color_bar",
    "colorize_disparity",
    "colorize_error",
    "comparison_panel",
    "disparity_scale",
]
