"""IGEV-Stereo's context network: a BatchNorm ResNet on the left image giving GRU states and context features."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import ResidualBlock, convolve_and_normalize

CONTEXT_CHANNELS = 64  # the width of the full-resolution stage, the network's largest maps


def _stage(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_channels, out_channels, stride), ResidualBlock(out_channels, out_channels))


class MultiBasicEncoder(nn.Module):
    """
    The context encoder: for each GRU level in use (1/4, 1/8, 1/16, the first `num_levels`) a hidden-state map and a
    context map. The stages and heads of the levels not in use are not built, so that every parameter gets a
    gradient (DDP requires it).

    Args:
        hidden_dims: GRU widths at 1/4, 1/8 and 1/16 (context maps have the same widths).
        num_levels: GRU levels in use (1 to 3).
    """

    def __init__(self, hidden_dims: list[int], num_levels: int):
        super().__init__()
        dim_4, dim_8, dim_16 = hidden_dims
        self.num_levels = num_levels
        self.conv1 = nn.Conv2d(3, CONTEXT_CHANNELS, kernel_size=7, stride=1, padding=3)
        self.norm1 = nn.BatchNorm2d(CONTEXT_CHANNELS)
        self.layer1 = _stage(CONTEXT_CHANNELS, CONTEXT_CHANNELS, stride=1)
        self.layer2 = _stage(CONTEXT_CHANNELS, 96, stride=2)
        self.layer3 = _stage(96, 128, stride=2)
        # index 0 of each level's heads is the hidden-state head, index 1 the context head
        self.outputs04 = nn.ModuleList(
            [nn.Sequential(ResidualBlock(128, 128), nn.Conv2d(128, dim_4, 3, padding=1)) for _ in range(2)]
        )
        if num_levels >= 2:
            self.layer4 = _stage(128, 128, stride=2)
            self.outputs08 = nn.ModuleList(
                [nn.Sequential(ResidualBlock(128, 128), nn.Conv2d(128, dim_8, 3, padding=1)) for _ in range(2)]
            )
        if num_levels == 3:
            self.layer5 = _stage(128, 128, stride=2)
            self.outputs16 = nn.ModuleList([nn.Conv2d(128, dim_16, 3, padding=1) for _ in range(2)])

    def forward(self, image: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(B, 3, H, W) -> `num_levels` pairs (hidden, context), each (B, C_l, H / 2^(l+2), W / 2^(l+2))."""
        x = F.relu(convolve_and_normalize(self.conv1, self.norm1, image))
        x = self.layer3(self.layer2(self.layer1(x)))
        levels = [tuple(head(x) for head in self.outputs04)]
        if self.num_levels >= 2:
            x = self.layer4(x)
            levels.append(tuple(head(x) for head in self.outputs08))
        if self.num_levels == 3:
            x = self.layer5(x)
            levels.append(tuple(head(x) for head in self.outputs16))
        return levels
