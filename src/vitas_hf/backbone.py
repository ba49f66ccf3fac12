"""The DINOv2 backbone from transformers, with the released code's position-embedding interpolation."""

from __future__ import annotations

import torch
from transformers import Dinov2Backbone, Dinov2Config
from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

from .interpolation import bicubic_interpolation_matrix

ORIGINAL_INTERPOLATION_OFFSET = 0.1


class ViTAStereoDinov2Embeddings(Dinov2Embeddings):
    """
    Dinov2 embeddings whose position-embedding grid is resized as facebookresearch/dinov2 does, which the released
    ViTAStereo weights were trained with: bicubic with `scale_factor = ((h + 0.1) / s, (w + 0.1) / s)` for an
    `s x s` grid and an `h x w` token grid, no antialias. transformers' rule (`size=(h, w)`) samples other points.
    The resize runs as two interpolation matrices, which stay exact for every size in an exported graph.
    """

    def interpolate_pos_encoding(self, embeddings: torch.Tensor, height: int, width: int) -> torch.Tensor:
        num_patches = embeddings.shape[1] - 1
        num_positions = self.position_embeddings.shape[1] - 1
        if num_patches == num_positions and height == width:
            return self.position_embeddings
        patch_height, patch_width = self.patch_embeddings.patch_size
        grid = int(num_positions**0.5)
        rows, columns = height // patch_height, width // patch_width
        device = self.position_embeddings.device
        row_weights = bicubic_interpolation_matrix(rows, grid, (rows + ORIGINAL_INTERPOLATION_OFFSET) / grid, device)
        column_weights = bicubic_interpolation_matrix(
            columns, grid, (columns + ORIGINAL_INTERPOLATION_OFFSET) / grid, device
        )
        class_embedding = self.position_embeddings[:, :1]
        patch_embedding = self.position_embeddings[0, 1:].reshape(grid, grid, -1).float()
        patch_embedding = torch.einsum("yi,ijc,xj->yxc", row_weights, patch_embedding, column_weights)
        patch_embedding = patch_embedding.reshape(1, rows * columns, -1).to(self.position_embeddings.dtype)
        return torch.cat((class_embedding, patch_embedding), dim=1)


def build_dinov2_backbone(config: Dinov2Config, position_embedding_interpolation: str) -> Dinov2Backbone:
    """A `Dinov2Backbone` whose embeddings interpolate positions by the named rule ("original" or "transformers")."""
    backbone = Dinov2Backbone(config)
    if position_embedding_interpolation == "original":
        backbone.embeddings = ViTAStereoDinov2Embeddings(config)
    return backbone
