"""What a cost-volume back end returns. Its input, the adapter's [`~vitas_hf.adapter.pyramid.FeaturePyramid`], is
defined beside the adapter, so that the adapter needs nothing from the back ends."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class StereoBackendOutput:
    """
    What a back end returns; disparities are in full-resolution pixels, (B, H, W).

    Attributes:
        predicted_disparity: the final disparity.
        initial_disparity: the back end's first estimate, when asked for.
        disparity_predictions: the disparity after every refinement step, when asked for.
        vertical_flow_predictions: for a back end that estimates a 2D flow (CREStereo), the vertical component of
            every step, which its loss drives to 0; when asked for.
    """

    predicted_disparity: torch.Tensor
    initial_disparity: torch.Tensor | None = None
    disparity_predictions: tuple[torch.Tensor, ...] | None = None
    vertical_flow_predictions: tuple[torch.Tensor, ...] | None = None
