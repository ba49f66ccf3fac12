"""The DINOv2 backbone from transformers, with the released code's position-embedding interpolation."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from transformers import Dinov2Backbone, Dinov2Config
from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

ORIGINAL_INTERPOLATION_OFFSET = 0.1


class ViTAStereoDinov2Embeddings(Dinov2Embeddings):
    """
    Dinov2 embeddings whose position-embedding grid is resized as facebookresearch/dinov2 does, which the released
    ViTAStereo weights were trained with: bicubic with `scale_factor = ((h + 0.1) / s, (w + 0.1) / s)` for an
    `s x s` grid and an `h x w` token grid, no antialias. transformers' rule (`size=(h, w)`) samples other points.
    """

    def interpolate_pos_encoding(self, embeddings: torch.Tensor, height: int, width: int) -> torch.Tensor:
        num_patches = embeddings.shape[1] - 1
        num_positions = self.position_embeddings.shape[1] - 1
        if num_patches == num_positions and height == width:
            return self.position_embeddings
        patch_height, patch_width = self.patch_embeddings.patch_size
        grid = int(num_positions**0.5)
        scale_h = (height // patch_height + ORIGINAL_INTERPOLATION_OFFSET) / grid
        scale_w = (width // patch_width + ORIGINAL_INTERPOLATION_OFFSET) / grid
        class_embedding = self.position_embeddings[:, :1]
        patch_embedding = self.position_embeddings[:, 1:].reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
        patch_embedding = F.interpolate(
            patch_embedding.float(), scale_factor=(scale_h, scale_w), mode="bicubic", antialias=False
        ).to(self.position_embeddings.dtype)
        patch_embedding = patch_embedding.permute(0, 2, 3, 1).reshape(1, -1, class_embedding.shape[-1])
        return torch.cat((class_embedding, patch_embedding), dim=1)


def build_dinov2_backbone(config: Dinov2Config, position_embedding_interpolation: str) -> Dinov2Backbone:
    """A `Dinov2Backbone` whose embeddings interpolate positions by the named rule ("original" or "transformers")."""
    backbone = Dinov2Backbone(config)
    if position_embedding_interpolation == "original":
        backbone.embeddings = ViTAStereoDinov2Embeddings(config)
    return backbone
