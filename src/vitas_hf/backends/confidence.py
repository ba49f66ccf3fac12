"""Training-free confidences of a back end's final disparity, read from the matching evidence its pass already has:
the probability mass that a matching distribution puts within a small radius of the predicted disparity (a peaked
distribution centred on the estimate: confident; a flat, shifted or two-peaked one: not). Each is (B, H, W) in
[0, 1] at full resolution; a back end without a disparity volume (GMStereo, CREStereo) uses
[`~vitas_hf.backends.gmstereo.matching.matching_confidence`]. docs/inference.md ("Confidence") has their measured quality."""

from __future__ import annotations

import torch

CONFIDENCE_RADIUS = 1.0
"""Half-width, in pixels of the matching scale (1/4 for every back end: 4 full-resolution pixels), of the band around
the predicted disparity whose probability mass is the confidence."""


def volume_confidence(
    probabilities: torch.Tensor, disparity: torch.Tensor, radius: float = CONFIDENCE_RADIUS
) -> torch.Tensor:
    """
    The mass of a disparity distribution within `radius` of the final disparity, per full-resolution pixel.

    Candidate `k` of a working-scale cell holds the mass of disparities in `[k - 1/2, k + 1/2]`; the mass of a band is
    read from the cumulative distribution, linearly between candidates, in the cell that covers the pixel, at the
    pixel's own disparity (so a pixel whose estimate left its cell's peak, e.g. at a depth edge, scores low).

    Args:
        probabilities: (B, D, h, w), over the disparities `0..D-1` in pixels of the working scale (`w / W` of the
            full resolution), summing to 1 over `D`.
        disparity: (B, H, W) final disparity in full-resolution pixels.
        radius: half-width of the band in working-scale pixels.

    Returns:
        (B, H, W) float32 in [0, 1].
    """
    batch, candidates, height, width = probabilities.shape
    full_height, full_width = disparity.shape[-2:]
    cells = height * width
    cumulative = torch.cat(
        (probabilities.new_zeros(batch, 1, height, width, dtype=torch.float32), probabilities.float().cumsum(1)), 1
    ).flatten(1)  # (B, (D + 1) * h * w): entry k of a cell is the mass of the candidates below k
    device = disparity.device
    rows = torch.arange(full_height, device=device) * height // full_height
    columns = torch.arange(full_width, device=device) * width // full_width
    cell = (rows.view(-1, 1) * width + columns.view(1, -1)).view(1, -1)  # (1, H * W)
    position = disparity.detach().float().flatten(1) * (width / full_width)

    def mass_below(edge: torch.Tensor) -> torch.Tensor:
        boundary = (edge + 0.5).clamp(0, candidates)
        lower = boundary.floor().clamp(max=candidates - 1)
        fraction = boundary - lower
        index = lower.long() * cells + cell
        return cumulative.gather(1, index) * (1 - fraction) + cumulative.gather(1, index + cells) * fraction

    mass = mass_below(position + radius) - mass_below(position - radius)
    return mass.clamp(0, 1).view(batch, full_height, full_width)


__all__ = ["CONFIDENCE_RADIUS", "volume_confidence"]
