"""The DINOv2 backbone from transformers, with the released code's position-embedding interpolation."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers import Dinov2Backbone, Dinov2Config
from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

from . import hardware
from .attention import ATTENTION_IMPLEMENTATION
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
        channels = self.position_embeddings.shape[-1]
        rows, columns = height // patch_height, width // patch_width
        device = self.position_embeddings.device
        row_weights = bicubic_interpolation_matrix(rows, grid, (rows + ORIGINAL_INTERPOLATION_OFFSET) / grid, device)
        column_weights = bicubic_interpolation_matrix(
            columns, grid, (columns + ORIGINAL_INTERPOLATION_OFFSET) / grid, device
        )
        class_embedding = self.position_embeddings[:, :1]
        patch_embedding = self.position_embeddings[0, 1:].reshape(grid, grid * channels).float()
        # two matrix products rather than one three-operand einsum, whose contraction path opt_einsum (when
        # installed) would choose for the traced sizes, fixing them in an exported graph
        patch_embedding = (row_weights @ patch_embedding).reshape(rows, grid, channels)  # (rows, grid, C)
        patch_embedding = column_weights @ patch_embedding  # (rows, columns, C)
        patch_embedding = patch_embedding.reshape(1, rows * columns, channels).to(self.position_embeddings.dtype)
        return torch.cat((class_embedding, patch_embedding), dim=1)


class InPlaceGELU(nn.Module):
    """
    The exact (erf) GELU of DINOv2's MLP, computed in place on its input (the first linear layer's output, which
    nothing else reads) where no gradient needs that input. The values are those of `F.gelu`; what is saved is the
    new (B, tokens, 4 C) output: writing it into freshly allocated pages cost more than the GELU itself, about 2x its
    in-place time per call at ViT-L sizes (docs/performance.md, "Where a pass goes, per operator"). Traced graphs keep
    the plain operator.
    """

    def forward(self, hidden_state: torch.Tensor) -> torch.Tensor:
        if hidden_state.requires_grad or hardware.is_tracing():
            return F.gelu(hidden_state)
        return torch.ops.aten.gelu_(hidden_state)


def hooked_feature_maps(backbone: Dinov2Backbone, pixel_values: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """
    The feature maps of `backbone`'s hooked blocks (`out_indices`), as `Dinov2Backbone.forward` gives them, keeping
    only those: transformers' forward collects every block's output (25 maps for ViT-L) before picking four, 21 maps
    of (B, tokens, width) that nobody reads (400 MB at 384 x 1280 in float32), and runs the blocks after the last
    hook. A function rather than a subclass, so that the module stays transformers' `Dinov2Backbone`, whose class
    name selects transformers' key renaming of saved DINOv2 weights.

    Args:
        backbone: the DINOv2 backbone.
        pixel_values: (B, 3, H, W) images, H and W multiples of the patch size.

    Returns:
        One (B, width, H / patch, W / patch) map per hook, after the final norm.
    """
    batch_size, _, height, width = pixel_values.shape
    patch_height, patch_width = backbone.embeddings.patch_embeddings.patch_size
    hooks = sorted(backbone.out_indices)
    hidden_state = backbone.embeddings(pixel_values)
    kept = [hidden_state] if hooks[0] == 0 else []
    for index, layer in enumerate(backbone.encoder.layer[: hooks[-1]], start=1):
        hidden_state = layer(hidden_state)
        if index in hooks:
            kept.append(hidden_state)
    feature_maps = []
    for hidden_state in kept:
        if backbone.config.apply_layernorm:
            hidden_state = backbone.layernorm(hidden_state)
        if backbone.config.reshape_hidden_states:
            # (B, 1 + h w, C) -> (B, C, h, w), the class token dropped
            hidden_state = hidden_state[:, 1:].reshape(batch_size, height // patch_height, width // patch_width, -1)
            hidden_state = hidden_state.permute(0, 3, 1, 2).contiguous()
        feature_maps.append(hidden_state)
    return tuple(feature_maps)


def build_dinov2_backbone(config: Dinov2Config, position_embedding_interpolation: str) -> Dinov2Backbone:
    """A `Dinov2Backbone` whose embeddings interpolate positions by the named rule ("original" or "transformers")."""
    backbone = Dinov2Backbone(config)
    if backbone.config._attn_implementation == "sdpa":  # the same kernel, with its CPU route (vitas_hf.attention)
        backbone.config._attn_implementation = ATTENTION_IMPLEMENTATION
    if position_embedding_interpolation == "original":
        backbone.embeddings = ViTAStereoDinov2Embeddings(config)
    if config.hidden_act == "gelu" and not config.use_swiglu_ffn:
        for layer in backbone.encoder.layer:
            layer.mlp.activation_fn = InPlaceGELU()
    return backbone
