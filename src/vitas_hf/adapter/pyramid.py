"""The adapter's output, which every back end takes: the feature pyramid of both views."""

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

    `left[i]` and `right[i]` are (B, C_i, H / 2^(i+2), W / 2^(i+2)). `stacked[i]`, where the pyramid was made from
    both views in one batch ([`FeaturePyramid.from_stacked_views`]), is that (2B, C_i, ...) batch, left views first,
    of which `left[i]` and `right[i]` are the halves.
    """

    left: list[torch.Tensor]
    right: list[torch.Tensor]
    stacked: list[torch.Tensor] | None = None

    @classmethod
    def from_stacked_views(cls, levels: list[torch.Tensor]) -> FeaturePyramid:
        """Splits (2B, ...) maps, left views first, into the two views (slices, no copies)."""
        left, right = zip(*(split_views(level) for level in levels), strict=True)
        return cls(left=list(left), right=list(right), stacked=list(levels))

    def stacked_level(self, index: int) -> torch.Tensor:
        """Level `index` of both views as one (2B, C, h, w) batch, left views first; a copy only if not made so."""
        if self.stacked is not None:
            return self.stacked[index]
        return torch.cat((self.left[index], self.right[index]), dim=0)


__all__ = [
    "FeaturePyramid",
    "split_views",
]
