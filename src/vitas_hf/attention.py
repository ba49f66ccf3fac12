"""
Scaled dot-product attention, with a route around PyTorch's fused CPU kernel where that kernel is the slow one: the
DINOv2 backbone's attention (registered with transformers as `ATTENTION_IMPLEMENTATION`) and the adapter's window
attention go through here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward

from . import hardware

QUERY_BLOCK = 64
"""Queries per block of [`blocked_attention`]: a score block of (..., 64, keys) stays in cache; 64 to 128 ran fastest
for DINOv2's attention from 513 to 3073 tokens (AMD Zen 5, bfloat16, 1 thread), and for a 64-wide head the block is
no larger than the query itself."""

ATTENTION_IMPLEMENTATION = "vitas_sdpa"
"""The name under which [`dinov2_attention`] is registered with transformers' `AttentionInterface`: `sdpa` with the
CPU route of [`scaled_dot_product_attention`]. The backbone takes it where transformers chose `sdpa`."""


def _takes_blocked_route(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, attn_mask) -> bool:
    """Inference (no gradient wanted), not traced, a float or no mask, on a device and compute dtype where
    [`vitas_hf.hardware.blocked_attention_is_faster`]."""
    if hardware.is_tracing() or (attn_mask is not None and not attn_mask.is_floating_point()):
        return False
    if torch.is_grad_enabled() and (query.requires_grad or key.requires_grad or value.requires_grad):
        return False
    return hardware.blocked_attention_is_faster(query.device, hardware.compute_dtype(query))


def blocked_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attn_mask: torch.Tensor | None = None,
    scale: float | None = None,
) -> torch.Tensor:
    """
    `softmax(query key^T * scale + attn_mask) value`, [`QUERY_BLOCK`] queries at a time: each block's scores are
    whole rows, so its softmax is exact, and only a (..., QUERY_BLOCK, S) block of scores exists at once. The query
    is scaled before its product with the keys, as the released DINOv2 does.

    Args:
        query: (..., L, E).
        key: (..., S, E).
        value: (..., S, E_v).
        attn_mask: additive float mask broadcastable to (..., L, S), or None.
        scale: defaults to `E ** -0.5`.

    Returns:
        (..., L, E_v).
    """
    scale = query.shape[-1] ** -0.5 if scale is None else scale
    # contiguous once: the heads of a transposed (B, L, heads, E) projection would be copied by every product
    query = (query * scale).contiguous()
    key_transposed, value = key.contiguous().transpose(-2, -1), value.contiguous()
    blocks = []
    for start in range(0, query.shape[-2], QUERY_BLOCK):
        rows = slice(start, start + QUERY_BLOCK)
        scores = torch.matmul(query[..., rows, :], key_transposed)
        if attn_mask is not None:
            scores = scores + (attn_mask if attn_mask.shape[-2] == 1 else attn_mask[..., rows, :])
        blocks.append(torch.matmul(scores.softmax(dim=-1), value))
    return torch.cat(blocks, dim=-2) if len(blocks) > 1 else blocks[0]


def scaled_dot_product_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attn_mask: torch.Tensor | None = None,
    scale: float | None = None,
) -> torch.Tensor:
    """
    `F.scaled_dot_product_attention(query, key, value, attn_mask=attn_mask, scale=scale)`, (..., L, E) queries,
    (..., S, E) keys, (..., S, E_v) values -> (..., L, E_v); at inference where PyTorch's fused kernel is slow
    ([`vitas_hf.hardware.blocked_attention_is_faster`]: bfloat16 on CPUs with AVX-512 BF16 but no AMX), the same
    sums as [`blocked_attention`]. Training, traced graphs, boolean masks and every other device and dtype keep the
    fused kernel.
    """
    if _takes_blocked_route(query, key, value, attn_mask):
        return blocked_attention(query, key, value, attn_mask, scale)
    return F.scaled_dot_product_attention(query, key, value, attn_mask=attn_mask, scale=scale)


def dinov2_attention(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """
    transformers' `sdpa` attention function (its signature: (B, heads, L, head_dim) query, key and value; returns
    the (B, L, heads, head_dim) output and no weights), with the blocked route of [`scaled_dot_product_attention`].
    """
    if dropout or not _takes_blocked_route(query, key, value, attention_mask):
        return sdpa_attention_forward(module, query, key, value, attention_mask, dropout, scaling, **kwargs)
    output = blocked_attention(query, key, value, attention_mask, scaling)
    return output.transpose(1, 2).contiguous(), None


AttentionInterface.register(ATTENTION_IMPLEMENTATION, dinov2_attention)

__all__ = [
    "ATTENTION_IMPLEMENTATION",
    "QUERY_BLOCK",
    "blocked_attention",
    "dinov2_attention",
    "scaled_dot_product_attention",
]
