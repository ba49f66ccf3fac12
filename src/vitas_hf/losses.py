"""
The training losses of the back ends: the released ViTAStereo (IGEV-Stereo) one, GMStereo's and CREStereo's. Each
can weight the ground truth's fine structure, its depth edges and thin near structures, above the other pixels
(`edge_weight`, `thin_weight`), and can make the per-pixel error robust to gross errors (`robust_scale`); weights 1
and no robust scale give the released losses exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from .disparity import depth_edge_mask, thin_structure_mask, valid_disparity_mask

if TYPE_CHECKING:
    from .configuration_vitastereo import ViTAStereoConfig


def _check_label_shape(prediction: torch.Tensor, target: torch.Tensor) -> None:
    if prediction.shape != target.shape:
        raise ValueError(
            f"labels must have the shape of the predicted disparity {tuple(prediction.shape)}, got {tuple(target.shape)}"
        )


def _valid_pixels(
    target: torch.Tensor, max_disparity: float, valid_mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The pixels whose ground truth counts, and the target with 0 at the others (so that no NaN reaches a gradient)."""
    valid = valid_disparity_mask(target, max_disparity)
    if valid_mask is not None:
        valid = valid & valid_mask.bool()
    return valid, torch.where(valid, target, torch.zeros_like(target))


def structure_weights(target: torch.Tensor, edge_weight: float = 1.0, thin_weight: float = 1.0) -> torch.Tensor | None:
    """
    (B, H, W) loss weights from the ground truth's structure: `thin_weight` on thin near structures
    ([`~vitas_hf.disparity.thin_structure_mask`], up to 5 px wide), `edge_weight` on the other pixels within 2 px of
    a depth edge ([`~vitas_hf.disparity.depth_edge_mask`], a jump above 1 px), 1 elsewhere. None when both weights
    are 1 (every pixel alike).
    """
    if edge_weight <= 0 or thin_weight <= 0:
        raise ValueError(f"loss weights must be positive, got edge_weight={edge_weight}, thin_weight={thin_weight}")
    if edge_weight == 1 and thin_weight == 1:
        return None
    target = target.detach().float()
    weights = torch.where(depth_edge_mask(target), edge_weight, 1.0)
    return torch.where(thin_structure_mask(target), thin_weight, weights)


def config_loss_options(config: ViTAStereoConfig) -> dict[str, float | None]:
    """A `ViTAStereoConfig`'s loss options (`loss_edge_weight`, `loss_thin_weight`, `loss_robust_scale`), as the
    keyword arguments of the losses here."""
    return {
        "edge_weight": config.loss_edge_weight,
        "thin_weight": config.loss_thin_weight,
        "robust_scale": config.loss_robust_scale,
    }


def robust_error(error: torch.Tensor, scale: float | None) -> torch.Tensor:
    """
    A per-pixel error map `e >= 0` (an L1 or smooth-L1 term) made robust to gross errors: `scale * log(1 + e /
    scale)`, of the same shape. It is about `e` for errors well below `scale` px and grows only logarithmically
    above, so an error of `e` px pulls with `scale / (scale + e)` of its gradient: a mean of it counts more how many
    pixels are nearly right and less how far off the gross errors are. `scale=None` returns `error` itself (the
    released losses).
    """
    if scale is None:
        return error
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"the robust scale must be a positive number of pixels, got {scale}")
    return scale * torch.log1p(error / scale)


def _masked_target_and_mean(
    target: torch.Tensor,
    max_disparity: float,
    valid_mask: torch.Tensor | None,
    weights: torch.Tensor | None,
    robust_scale: float | None,
) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
    """The target with 0 at the pixels that do not count, and the mean of an error map over the pixels that do,
    made robust by [`robust_error`] and weighted by `weights` if given (NaN when no pixel counts)."""
    valid, target = _valid_pixels(target, max_disparity, valid_mask)
    weights = valid if weights is None else torch.where(valid, weights, torch.zeros_like(weights))
    total = weights.sum()  # 0: every mean is 0 / 0 = NaN

    def masked_mean(error: torch.Tensor) -> torch.Tensor:
        error = robust_error(torch.where(valid, error, torch.zeros_like(error)), robust_scale)
        return (error * weights).sum() / total

    return target, masked_mean


def sequence_loss_terms(
    initial_disparity: torch.Tensor,
    disparity_predictions: Sequence[torch.Tensor],
    target: torch.Tensor,
    max_disparity: float = 192,
    gamma: float = 0.9,
    valid_mask: torch.Tensor | None = None,
    edge_weight: float = 1.0,
    thin_weight: float = 1.0,
    robust_scale: float | None = None,
) -> list[torch.Tensor]:
    """
    The terms of [`sequence_loss`], one scalar each, in its order: the initial disparity's smooth-L1 mean, then each
    iteration's weighted L1 mean. Their sum, first to last, is the loss; apart, they show what each iteration is
    taught (`benchmarks/diagnose_refinement.py`). Arguments as [`sequence_loss`]'s.
    """
    _check_label_shape(initial_disparity, target)
    if len(disparity_predictions) == 0:
        raise ValueError("the sequence loss needs at least one disparity prediction")
    weights = structure_weights(target, edge_weight, thin_weight)
    target, masked_mean = _masked_target_and_mean(target, max_disparity, valid_mask, weights, robust_scale)
    terms = [masked_mean(F.smooth_l1_loss(initial_disparity, target, reduction="none"))]
    n = len(disparity_predictions)
    decay = gamma ** (15 / (n - 1)) if n > 1 else 1.0
    for i, prediction in enumerate(disparity_predictions):
        terms.append(decay ** (n - i - 1) * masked_mean((prediction - target).abs()))
    return terms


def sequence_loss(
    initial_disparity: torch.Tensor,
    disparity_predictions: Sequence[torch.Tensor],
    target: torch.Tensor,
    max_disparity: float = 192,
    gamma: float = 0.9,
    valid_mask: torch.Tensor | None = None,
    edge_weight: float = 1.0,
    thin_weight: float = 1.0,
    robust_scale: float | None = None,
) -> torch.Tensor:
    """
    The released sequence loss: smooth-L1 on the (upsampled) initial disparity, plus the L1 error of every GRU
    iteration `i` of `n` weighted by `(gamma ** (15 / (n - 1))) ** (n - i - 1)`, each averaged over valid pixels.

    Args:
        initial_disparity: (B, H, W) initial disparity from the geometry volume, at full resolution.
        disparity_predictions: `n` tensors (B, H, W), one per iteration, at full resolution.
        target: (B, H, W) ground-truth disparity; 0 (or NaN / inf) marks unknown pixels.
        max_disparity: ground truth at or above this value is ignored.
        gamma: decay of the iteration weights.
        valid_mask: optional (B, H, W) boolean mask, combined with the ground-truth validity.
        edge_weight, thin_weight: the weights of depth-edge and thin-structure pixels in every mean
            ([`structure_weights`]); 1 and 1 are the released loss.
        robust_scale: if given, every pixel's term `l` (L1, or smooth-L1 for the initial disparity) counts as
            `robust_scale * log(1 + l / robust_scale)` ([`robust_error`]) before the weights; None is the released
            loss.

    Returns:
        A scalar loss. With no valid pixel at all it is NaN, a mean over nothing: such labels hold nothing to learn
        from, and a loss of 0 would pass for a perfect prediction. Leave those samples out (as
        `vitas_hf.training.GuardedOptimizationStep` does) or skip non-finite losses.
    """
    terms = sequence_loss_terms(
        initial_disparity, disparity_predictions, target, max_disparity, gamma, valid_mask, edge_weight, thin_weight,
        robust_scale,
    )
    return sum(terms[1:], terms[0])


def smooth_l1_sequence_loss(
    disparity_predictions: Sequence[torch.Tensor],
    target: torch.Tensor,
    max_disparity: float = 192,
    gamma: float = 0.9,
    valid_mask: torch.Tensor | None = None,
    edge_weight: float = 1.0,
    thin_weight: float = 1.0,
    robust_scale: float | None = None,
) -> torch.Tensor:
    """
    GMStereo's sequence loss: the smooth-L1 error of every prediction `i` of `n`, averaged over valid pixels,
    weighted by `gamma ** (n - i - 1)`.

    Args:
        disparity_predictions: `n` tensors (B, H, W) at full resolution, first to last.
        target: (B, H, W) ground-truth disparity; 0 (or NaN / inf) marks unknown pixels.
        max_disparity: ground truth at or above this value is ignored.
        gamma: decay of the weights.
        valid_mask: optional (B, H, W) boolean mask, combined with the ground-truth validity.
        edge_weight, thin_weight, robust_scale: as [`sequence_loss`]'s.

    Returns:
        A scalar loss; NaN with no valid pixel, as [`sequence_loss`].
    """
    if len(disparity_predictions) == 0:
        raise ValueError("smooth_l1_sequence_loss needs at least one disparity prediction")
    _check_label_shape(disparity_predictions[0], target)
    weights = structure_weights(target, edge_weight, thin_weight)
    target, masked_mean = _masked_target_and_mean(target, max_disparity, valid_mask, weights, robust_scale)
    n = len(disparity_predictions)
    return sum(
        gamma ** (n - i - 1) * masked_mean(F.smooth_l1_loss(prediction, target, reduction="none"))
        for i, prediction in enumerate(disparity_predictions)
    )


def flow_sequence_loss(
    disparity_predictions: Sequence[torch.Tensor],
    vertical_flow_predictions: Sequence[torch.Tensor],
    target: torch.Tensor,
    max_disparity: float = 192,
    gamma: float = 0.8,
    valid_mask: torch.Tensor | None = None,
    edge_weight: float = 1.0,
    thin_weight: float = 1.0,
    robust_scale: float | None = None,
) -> torch.Tensor:
    """
    CREStereo's sequence loss on 2D flow predictions: for every step `i` of `n`, the L1 error of the flow against
    (disparity, 0) at valid pixels, averaged over both components of all pixels as CREStereo does (invalid ones count
    as 0 error), weighted by `gamma ** (n - i - 1)`.

    Args:
        disparity_predictions, vertical_flow_predictions: `n` tensors (B, H, W) each, the horizontal (disparity) and
            vertical flow of every step at full resolution.
        target: (B, H, W) ground-truth disparity; 0 (or NaN / inf) marks unknown pixels.
        max_disparity: ground truth at or above this value is ignored.
        gamma: decay of the weights.
        valid_mask: optional (B, H, W) boolean mask, combined with the ground-truth validity.
        edge_weight, thin_weight: as [`sequence_loss`]'s; the mean then runs over the weights of all pixels.
        robust_scale: as [`sequence_loss`]'s, on each pixel's error of both components together.

    Returns:
        A scalar loss. NaN with no valid pixel, as [`sequence_loss`] (CREStereo's would be 0 there).
    """
    if len(disparity_predictions) == 0 or len(disparity_predictions) != len(vertical_flow_predictions):
        raise ValueError("flow_sequence_loss needs as many (at least one) horizontal and vertical predictions")
    _check_label_shape(disparity_predictions[0], target)
    weights = structure_weights(target, edge_weight, thin_weight)
    valid, target = _valid_pixels(target, max_disparity, valid_mask)
    # CREStereo's mean runs over both flow components of every pixel, not over the valid ones
    total = 2 * (target.numel() if weights is None else weights.sum())

    def mean_error(horizontal: torch.Tensor, vertical: torch.Tensor) -> torch.Tensor:
        error = torch.where(valid, (horizontal - target).abs() + vertical.abs(), torch.zeros_like(target))
        error = robust_error(error, robust_scale)
        return (error if weights is None else error * weights).sum() / total

    n = len(disparity_predictions)
    loss = sum(
        gamma ** (n - i - 1) * mean_error(horizontal, vertical)
        for i, (horizontal, vertical) in enumerate(zip(disparity_predictions, vertical_flow_predictions, strict=True))
    )
    return torch.where(valid.any(), loss, torch.full_like(loss, float("nan")))


__all__ = [
    "config_loss_options",
    "flow_sequence_loss",
    "robust_error",
    "sequence_loss",
    "sequence_loss_terms",
    "smooth_l1_sequence_loss",
    "structure_weights",
]
