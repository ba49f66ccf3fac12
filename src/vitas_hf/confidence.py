"""What a caller does with the model's per-pixel confidence (`result["confidence"]` of the pipeline, (H, W) in
[0, 1]): a validity mask at a threshold, combined with the left-right check's when both are given, and an 8-bit PNG
of it. The confidence itself is computed by the back ends ([`~vitas_hf.backends.confidence`])."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

CONFIDENCE_PNG_SCALE = 255
"""`<name>_confidence.png` stores `round(confidence * CONFIDENCE_PNG_SCALE)` as 8-bit grey: 0 is no confidence, 255
full; divide by 255 to read it back (to within 1/510)."""


def check_min_confidence(min_confidence: float) -> float:
    """`min_confidence` as a float, or a one-line `ValueError` unless it lies in [0, 1]."""
    value = float(min_confidence)
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise ValueError(f"min_confidence must lie in [0, 1], got {min_confidence}")
    return value


def confidence_mask(
    confidence: torch.Tensor, min_confidence: float, valid_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """
    The pixels to keep: confidence at least `min_confidence`, and inside `valid_mask` (the left-right check's) when
    one is given, as `--lr-check`'s mask blanks depth, the point cloud and the coloured disparity.

    Args:
        confidence: (H, W) or (B, H, W) in [0, 1].
        min_confidence: the threshold, in [0, 1] ([`check_min_confidence`]).
        valid_mask: bool, the same shape, optional.

    Returns:
        bool tensor of `confidence`'s shape.
    """
    keep = confidence >= check_min_confidence(min_confidence)
    if valid_mask is not None:
        if valid_mask.shape != confidence.shape:
            raise ValueError(
                f"valid_mask {tuple(valid_mask.shape)} and confidence {tuple(confidence.shape)} differ in shape"
            )
        keep &= valid_mask.to(torch.bool)
    return keep


def confidence_to_uint8(confidence: torch.Tensor) -> np.ndarray:
    """(H, W) confidence in [0, 1] -> (H, W) uint8, `round(confidence * CONFIDENCE_PNG_SCALE)`."""
    values = confidence.detach().float().clamp(0, 1).cpu().numpy()
    return np.rint(values * CONFIDENCE_PNG_SCALE).astype(np.uint8)


def save_confidence_png(confidence: torch.Tensor, path: str | Path) -> Path:
    """Writes (H, W) `confidence` to `path` as an 8-bit grey PNG on the [`CONFIDENCE_PNG_SCALE`] scale; returns the
    path. Raises `OSError` naming it when it cannot be written."""
    path = Path(path)
    if not cv2.imwrite(str(path), confidence_to_uint8(confidence)):
        raise OSError(f"Could not write {path}")
    return path


__all__ = [
    "CONFIDENCE_PNG_SCALE",
    "check_min_confidence",
    "confidence_mask",
    "confidence_to_uint8",
    "save_confidence_png",
]
