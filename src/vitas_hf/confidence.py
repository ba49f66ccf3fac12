"""What a caller does with the model's per-pixel confidence (`result["confidence"]` of the pipeline, (H, W) in
[0, 1]): a validity mask at a threshold, combined with the left-right check's when both are given, an 8-bit PNG
of it, and its sparsification curve (how it is measured). The confidence itself is computed by the back ends ([`~vitas_hf.backends.confidence`])."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

CONFIDENCE_PNG_SCALE = 255
"""`<name>_confidence.png` stores `round(confidence * CONFIDENCE_PNG_SCALE)` as 8-bit grey: 0 is no confidence, 255
full; divide by 255 to read it back (to within 1/510)."""


def check_min_confidence(min_confidence: float, name: str = "min_confidence") -> float:
    """`min_confidence` as a float, or a one-line `ValueError` (naming it `name`) unless it lies in [0, 1]."""
    value = float(min_confidence)
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise ValueError(f"{name} must lie in [0, 1], got {min_confidence}")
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


SPARSIFICATION_DENSITIES = tuple(round(0.05 * step, 2) for step in range(1, 21))
"""The kept fractions of pixels at which a sparsification curve is read: 0.05, 0.10, ..., 1.0."""


def sparsification_curve(
    error: torch.Tensor,
    score: torch.Tensor,
    densities: tuple[float, ...] = SPARSIFICATION_DENSITIES,
    bad_threshold: float = 2.0,
) -> dict[str, list[float]]:
    """
    EPE and bad-`bad_threshold` (%) of the pixels kept at each density when the lowest-`score` pixels are removed
    first (the field's sparsification curve; with `score = -error` it is the oracle's).

    Args:
        error: (N,) absolute disparity errors of the scored pixels.
        score: (N,) their confidence (higher: kept longer).
        densities: kept fractions, each in (0, 1].
        bad_threshold: the bad-pixel threshold in pixels.

    Returns:
        `{"density": [...], "epe": [...], "bad": [...]}`, one entry per density.
    """
    order = torch.argsort(score.double(), descending=True, stable=True)
    ranked = error.double()[order]
    cumulative_error = ranked.cumsum(0)
    cumulative_bad = (ranked > bad_threshold).double().cumsum(0)
    curve: dict[str, list[float]] = {"density": [], "epe": [], "bad": []}
    for density in densities:
        kept = max(1, round(density * len(ranked)))
        curve["density"].append(density)
        curve["epe"].append((cumulative_error[kept - 1] / kept).item())
        curve["bad"].append(100 * (cumulative_bad[kept - 1] / kept).item())
    return curve


def sparsification_auc(curve: dict[str, list[float]], metric: str = "bad") -> float:
    """The area under one metric (`"epe"` or `"bad"`) of a [`sparsification_curve`] over its densities (trapezoids;
    random removal's area is the metric of all pixels times the density range)."""
    return float(np.trapezoid(curve[metric], curve["density"]))


__all__ = [
    "CONFIDENCE_PNG_SCALE",
    "SPARSIFICATION_DENSITIES",
    "check_min_confidence",
    "confidence_mask",
    "confidence_to_uint8",
    "save_confidence_png",
    "sparsification_auc",
    "sparsification_curve",
]
