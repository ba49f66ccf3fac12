"""
A learned confidence for the IGEV back end: a few convolutions on cheap per-pixel cues of the pass it follows (how
the geometry volume's distribution sits around the final disparity, how far the refinement moved from the initial
estimate, how rough the final disparity is, how well the right view warped by it matches the left one), trained on
synthetic scenes with exact ground truth to give the probability that a pixel's error is below
[`CORRECT_THRESHOLD`]. `scripts/train_confidence_head.py` fits it to a model folder; docs/inference.md
("Confidence") has its measured quality.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .gmstereo.matching import matching_confidence

CORRECT_THRESHOLD = 2.0
"""Full-resolution pixels: the head predicts the probability that a pixel's disparity error is below this."""

NUM_CONFIDENCE_FEATURES = 14
"""Channels of [`confidence_features`]."""

HEAD_CHANNELS = 16
"""Width of [`ConfidenceHead`]'s hidden convolutions."""

HEAD_DILATIONS = (1, 2, 4, 8, 1)
"""Dilations of [`ConfidenceHead`]'s 3 x 3 convolutions, one each."""


def _nearest_up(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, C, h, w) -> (B, C, H, W), each full-resolution pixel from the working-scale cell that covers it."""
    rows = torch.arange(size[0], device=maps.device) * maps.shape[-2] // size[0]
    columns = torch.arange(size[1], device=maps.device) * maps.shape[-1] // size[1]
    return maps[:, :, rows][:, :, :, columns]


def _local_std(maps: torch.Tensor, kernel: int) -> torch.Tensor:
    """(B, C, H, W) -> the standard deviation of each `kernel` x `kernel` neighbourhood (replicated borders)."""
    padded = F.pad(maps, [kernel // 2] * 4, mode="replicate")
    mean = F.avg_pool2d(padded, kernel, stride=1)
    return (F.avg_pool2d(padded**2, kernel, stride=1) - mean**2).clamp(min=0).sqrt()


def _warp_right(image_right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The right view sampled at `x - disparity` on each row ((B, C, H, W), bilinear) and (B, 1, H, W), how far in
    pixels that sample lies inside the image (negative: the match falls off the left edge)."""
    batch, _, height, width = image_right.shape
    columns = torch.arange(width, device=disparity.device, dtype=torch.float32).view(1, 1, width) - disparity
    rows = torch.arange(height, device=disparity.device, dtype=torch.float32).view(1, height, 1).expand_as(columns)
    grid = torch.stack((2 * columns / max(width - 1, 1) - 1, 2 * rows / max(height - 1, 1) - 1), dim=-1)
    warped = F.grid_sample(image_right.float(), grid, align_corners=True, padding_mode="border")
    return warped, columns[:, None]


def occlusion_depth(disparity: torch.Tensor) -> torch.Tensor:
    """
    (B, H, W) -> (B, H, W): how far, in pixels, each pixel's match `x - d(x)` in the right view lies behind the
    nearest match of a pixel to its right (`min over x' > x of x' - d(x')`), 0 where none is nearer: the pixels that
    the final disparity itself says are hidden in the right view (the uniqueness constraint, from one pass).
    """
    columns = torch.arange(disparity.shape[-1], device=disparity.device, dtype=torch.float32)
    matches = columns - disparity.float()
    nearest_right = torch.flip(torch.cummin(torch.flip(matches, dims=[-1]), dim=-1).values, dims=[-1])
    beyond = torch.full_like(matches[..., :1], float("inf"))
    return (matches - torch.cat((nearest_right[..., 1:], beyond), dim=-1)).clamp(min=0)


def confidence_features(
    probabilities: torch.Tensor,
    initial_disparity: torch.Tensor,
    disparity: torch.Tensor,
    image_left: torch.Tensor,
    image_right: torch.Tensor,
    match_left: torch.Tensor,
    match_right: torch.Tensor,
) -> torch.Tensor:
    """
    The [`ConfidenceHead`]'s inputs, per full-resolution pixel, each scaled to about unit range:

    - from the geometry volume's distribution over its working-scale cell: its standard deviation, its peak
      probability, its mass within 1 and within 2 working pixels of the final disparity, the gap between the
      final disparity and the distribution's mean in standard deviations, and the gap to its most likely disparity;
    - the matching features' own verdict on the final disparity ([`matching_confidence`]);
    - the gap between the final and the (bilinearly upsampled) initial disparity;
    - the final disparity's roughness (standard deviation over 5 x 5 pixels) and its value over the volume's range;
    - the photometric residual of the right view warped by the final disparity (mean over colours, 3 x 3 average),
      the left view's texture (its 3 x 3 standard deviation), how far inside the right view the match falls, and
      how deep it is hidden there ([`occlusion_depth`]).

    Args:
        probabilities: (B, D, h, w), the geometry volume's distribution over disparities `0..D-1` of the working
            scale (1/4), summing to 1 over `D`.
        initial_disparity: (B, 1, h, w), its soft-argmin, in working-scale pixels.
        disparity: (B, H, W), the final disparity in full-resolution pixels.
        image_left, image_right: (B, 3, H, W), the normalised views.
        match_left, match_right: (B, C, h, w), the matching features of the two views at the working scale.

    Returns:
        (B, [`NUM_CONFIDENCE_FEATURES`], H, W) float32.
    """
    size = disparity.shape[-2:]
    scale = size[-1] / probabilities.shape[-1]  # full-resolution pixels per working pixel
    num_disparities = probabilities.shape[1]
    probabilities = probabilities.float()
    disparity = disparity.float()[:, None]  # (B, 1, H, W)

    candidates = torch.arange(num_disparities, device=probabilities.device, dtype=torch.float32).view(1, -1, 1, 1)
    mean = (probabilities * candidates).sum(1, keepdim=True)
    spread = (probabilities * (candidates - mean) ** 2).sum(1, keepdim=True).clamp(min=0).sqrt()
    final_working = F.adaptive_avg_pool2d(disparity, probabilities.shape[-2:]) / scale
    distance = (candidates - final_working).abs()
    near_1 = (probabilities * (distance <= 1)).sum(1, keepdim=True)
    near_2 = (probabilities * (distance <= 2)).sum(1, keepdim=True)
    peak = probabilities.amax(1, keepdim=True)
    offset = (final_working - mean).abs() / (spread + 0.5)
    mode = (final_working - probabilities.argmax(1, keepdim=True)).abs()
    volume = torch.cat((torch.log1p(spread), peak, near_1, near_2, torch.log1p(offset), torch.log1p(mode)), dim=1)

    initial = F.interpolate(initial_disparity.float() * scale, size=size, mode="bilinear", align_corners=False)
    warped, inside = _warp_right(image_right, disparity[:, 0])
    residual = F.avg_pool2d((warped - image_left.float()).abs().mean(1, keepdim=True), 3, stride=1, padding=1)
    texture = _local_std(image_left.float().mean(1, keepdim=True), 3)
    pixel = torch.cat(
        (
            matching_confidence(match_left.float(), match_right.float(), disparity[:, 0])[:, None],
            torch.log1p((disparity - initial).abs()),
            torch.log1p(_local_std(disparity, 5)),
            disparity / (num_disparities * scale),
            torch.log1p(residual),
            torch.log1p(texture),
            (inside / 16).clamp(-1, 1),
            torch.log1p(occlusion_depth(disparity[:, 0]))[:, None],
        ),
        dim=1,
    )
    return torch.cat((_nearest_up(volume, size), pixel), dim=1)


class ConfidenceHead(nn.Module):
    """
    3 x 3 convolutions dilated by [`HEAD_DILATIONS`] (ReLU after each; a receptive field of 33 pixels) and a 1 x 1
    one, from [`confidence_features`] to the logit of a pixel's disparity being right within
    [`CORRECT_THRESHOLD`], at full resolution; `forward` returns its sigmoid, (B, H, W) in [0, 1].
    """

    def __init__(self, channels: int = HEAD_CHANNELS):
        super().__init__()
        layers, width = [], NUM_CONFIDENCE_FEATURES
        for dilation in HEAD_DILATIONS:
            layers += [nn.Conv2d(width, channels, 3, padding=dilation, dilation=dilation), nn.ReLU()]
            width = channels
        self.layers = nn.Sequential(*layers, nn.Conv2d(channels, 1, 1))

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        """(B, [`NUM_CONFIDENCE_FEATURES`], H, W) -> (B, H, W) float32 logits."""
        weight = self.layers[0].weight
        return self.layers(features.to(weight.dtype)).float()[:, 0]

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, [`NUM_CONFIDENCE_FEATURES`], H, W) -> (B, H, W) float32 confidence in [0, 1]."""
        return torch.sigmoid(self.logits(features))


__all__ = [
    "CORRECT_THRESHOLD",
    "HEAD_CHANNELS",
    "HEAD_DILATIONS",
    "NUM_CONFIDENCE_FEATURES",
    "ConfidenceHead",
    "confidence_features",
    "occlusion_depth",
]
