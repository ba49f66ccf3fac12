"""The ViTAS adapter: SDM, then coarse-to-fine CAM and PAFM (Algorithm 1 of the paper)."""

from __future__ import annotations

import torch
from torch import nn

from ..configuration_vitastereo import ViTAStereoConfig
from .cam import CrossAttentionModule
from .pafm import PreservingAttentionFusionModule
from .pyramid import FeaturePyramid
from .sdm import ScaleDiversityModule


class ViTASAdapter(nn.Module):
    """
    Turns the four hooked DINOv2 maps of both views into a twin feature pyramid at 1/4, 1/8, 1/16 and 1/32.

    Starting at 1/32 the level goes through its CAM; each finer level is first fused with the coarser output by a
    PAFM, then goes through its own CAM. The weights are shared between the views, which travel as one batch.
    """

    def __init__(self, config: ViTAStereoConfig):
        super().__init__()
        channels = config.sdm_channels
        self.sdm = ScaleDiversityModule(config.backbone_config.hidden_size, channels, config.sdm_hidden_channels)
        self.pafm = nn.ModuleList(
            [
                PreservingAttentionFusionModule(
                    channels[level],
                    channels[level + 1],
                    config.pafm_num_heads,
                    config.pafm_channel_reduction,
                    config.pafm_drop_path,
                )
                for level in range(3)
            ]
        )
        self.cam = nn.ModuleList(
            [
                CrossAttentionModule(channels[level], splits, config.cam_num_layers, config.cam_ffn_expansion)
                for level, splits in enumerate(config.cam_num_splits)
            ]
        )

    def forward(self, backbone_maps: list[torch.Tensor]) -> FeaturePyramid:
        """
        Args:
            backbone_maps: four (2B, C_vit, H/16, W/16) maps, shallow to deep, left views first in the batch.

        Returns:
            The [`FeaturePyramid`] of both views, fine to coarse.
        """
        levels = self.sdm(backbone_maps)
        outputs = [None] * len(levels)
        features = self.cam[-1](levels[-1])
        outputs[-1] = features
        for level in reversed(range(len(levels) - 1)):
            features = self.cam[level](self.pafm[level](levels[level], features))
            outputs[level] = features
        return FeaturePyramid.from_stacked_views(outputs)


__all__ = [
    "ViTASAdapter",
]
