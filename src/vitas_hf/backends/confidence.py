"""Training-free confidences of a back end's final disparity, read from the matching evidence its pass already has:
how tightly a matching distribution gathers around the predicted disparity (a peaked distribution centred on the
estimate: confident; a flat, shifted or two-peaked one: not). Each is (B, H, W) in [0, 1] at full resolution. A back
end with a disparity volume (IGEV) uses [`volume_confidence`], the others (GMStereo, CREStereo)
[`~vitas_hf.backends.gmstereo.matching.matching_confidence`]; docs/inference.md ("Confidence") has their measured
quality."""

from __future__ import annotations

import torch

CONFIDENCE_RADIUS = 1.0
"""Half-width, in pixels of the matching scale (1/4 for every back end: 4 full-resolution pixels), of the band around
the predicted disparity whose probability mass is [`matching_confidence`]'s confidence."""

SPREAD_SCALE = 2.0
"""[`volume_confidence`]'s scale, in pixels of the volume's scale (1/4: 8 full-resolution pixels): a distribution
whose standard deviation is this many pixels gives a confidence of `exp(-1)`."""


def volume_confidence(probabilities: torch.Tensor, size: tuple[int, int], scale: float = SPREAD_SCALE) -> torch.Tensor:
    """
    `exp(-spread / scale)`, the spread being the standard deviation of a disparity distribution, per full-resolution
    pixel from the working-scale cell that covers it: a peaked distribution scores near 1, a flat or many-peaked one
    (textureless, occluded, repeated texture, a depth edge mixing two surfaces) low. (Its spread about the final
    disparity instead ranks errors worse on the synthetic split: docs/inference.md, "Confidence".)

    Args:
        probabilities: (B, D, h, w), over the disparities `0..D-1` in pixels of the working scale, summing to 1 over
            `D`.
        size: the full resolution (H, W).
        scale: the standard deviation, in working-scale pixels, that scores `exp(-1)`.

    Returns:
        (B, H, W) float32 in [0, 1].
    """
    height, width = probabilities.shape[-2:]
    probabilities = probabilities.float()
    candidates = torch.arange(probabilities.shape[1], device=probabilities.device, dtype=torch.float32).view(-1, 1, 1)
    mean = (probabilities * candidates).sum(1)
    variance = (probabilities * (candidates - mean[:, None]) ** 2).sum(1)  # (B, h, w)
    confidence = torch.exp(-variance.clamp(min=0).sqrt() / scale)
    rows = torch.arange(size[0], device=confidence.device) * height // size[0]
    columns = torch.arange(size[1], device=confidence.device) * width // size[1]
    return confidence[:, rows][:, :, columns]


__all__ = ["CONFIDENCE_RADIUS", "SPREAD_SCALE", "volume_confidence"]
