"""The Scale Diversity Module (SDM): one projection branch per hooked ViT layer, shallow to deep -> fine to coarse."""

from __future__ import annotations

import torch
from torch import nn


class ScaleDiversityModule(nn.Module):
    """
    Turns four 1/16-scale ViT maps into a 1/4, 1/8, 1/16, 1/32 pyramid (Sec. III-B of the paper).

    The shallowest hooked map goes to 1/4 (1x1 conv, then a 4x4 stride-4 transposed conv), the next to 1/8 (1x1 conv,
    2x2 stride-2 transposed conv), the next stays at 1/16 (1x1 conv) and the deepest goes to 1/32 (1x1 conv, 3x3
    stride-2 conv).

    Args:
        vit_channels: width of the ViT maps.
        out_channels: widths at 1/4, 1/8, 1/16, 1/32.
        hidden_channels: widths after the 1x1 projection at 1/4, 1/8 and 1/32.
    """

    def __init__(self, vit_channels: int, out_channels: list[int], hidden_channels: list[int]):
        super().__init__()
        hidden_4, hidden_8, hidden_32 = hidden_channels
        self.branches = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Conv2d(vit_channels, hidden_4, kernel_size=1),
                    nn.ConvTranspose2d(hidden_4, out_channels[0], kernel_size=4, stride=4),
                ),
                nn.Sequential(
                    nn.Conv2d(vit_channels, hidden_8, kernel_size=1),
                    nn.ConvTranspose2d(hidden_8, out_channels[1], kernel_size=2, stride=2),
                ),
                nn.Sequential(nn.Conv2d(vit_channels, out_channels[2], kernel_size=1)),
                nn.Sequential(
                    nn.Conv2d(vit_channels, hidden_32, kernel_size=1),
                    nn.Conv2d(hidden_32, out_channels[3], kernel_size=3, stride=2, padding=1),
                ),
            ]
        )

    def forward(self, vit_maps: list[torch.Tensor]) -> list[torch.Tensor]:
        """(N, C_vit, H/16, W/16) x 4, shallow to deep -> [(N, C_i, H / 2^(i+2), W / 2^(i+2)) for i in 0..3]."""
        return [branch(vit_map) for branch, vit_map in zip(self.branches, vit_maps, strict=True)]


__all__ = [
    "ScaleDiversityModule",
]
