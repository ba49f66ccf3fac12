"""The interface between the ViTAS adapter and a cost-volume back end."""

from __future__ import annotations

from dataclasses import dataclass

import torch


def split_views(stacked: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """
    (2B, ...) with the left views first -> the (B, ...) left and right halves. Slices rather than `chunk(2)`, whose
    chunk count `torch.export` cannot prove to be 2 for a symbolic batch.
    """
    batch = stacked.shape[0] // 2
    return stacked[:batch], stacked[batch:]


@dataclass
class FeaturePyramid:
    """
    The adapter's output: for each view, feature maps at 1/4, 1/8, 1/16 and 1/32 of the input, fine to coarse.

    `left[i]` and `right[i]` are (B, C_i, H / 2^(i+2), W / 2^(i+2)).
    """

    left: list[torch.Tensor]
    right: list[torch.Tensor]

    @classmethod
    def from_stacked_views(cls, levels: list[torch.Tensor]) -> FeaturePyramid:
        """Splits (2B, ...) maps, left views first, into the two views."""
        left, right = zip(*(split_views(level) for level in levels), strict=True)
        return cls(left=list(left), right=list(right))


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
