"""`vitas_hf.attention`: the blocked attention computes what the fused kernel computes, and takes over only where it is
measured faster (bfloat16 inference on CPUs with AVX-512 BF16 but no AMX), in the backbone and in the adapter."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from transformers.integrations.sdpa_attention import sdpa_attention_forward

from tests.helpers import tiny_model
from vitas_hf import attention, hardware


def _qkv(shape=(2, 3, 150, 16), keys=None, dtype=torch.float64):
    generator = torch.Generator().manual_seed(0)
    batch, heads, length, width = shape
    query = torch.randn(batch, heads, length, width, generator=generator, dtype=dtype)
    key, value = (torch.randn(batch, heads, keys or length, width, generator=generator, dtype=dtype) for _ in range(2))
    return query, key, value


@pytest.mark.parametrize("mask_shape", [None, (1, 1, 150, 150), (2, 3, 150, 150), (1, 1, 1, 150)])
def test_blocked_attention_is_the_fused_kernels_attention(mask_shape):
    query, key, value = _qkv()  # 150 queries: two whole blocks and a partial one
    mask = None if mask_shape is None else -100.0 * (torch.rand(mask_shape) > 0.7).double()
    expected = F.scaled_dot_product_attention(query, key, value, attn_mask=mask, scale=0.3)
    torch.testing.assert_close(attention.blocked_attention(query, key, value, mask, scale=0.3), expected)
    assert 150 > 2 * attention.QUERY_BLOCK


def test_blocked_attention_takes_other_key_counts_and_the_default_scale():
    query, key, value = _qkv(keys=40)
    expected = F.scaled_dot_product_attention(query, key, value)
    torch.testing.assert_close(attention.blocked_attention(query, key, value), expected)


@pytest.fixture
def blocked_calls(monkeypatch):
    """Counts the calls of `blocked_attention`, with the route declared faster on this CPU."""
    calls = []
    blocked = attention.blocked_attention

    def counted(*args, **kwargs):
        calls.append(args[0].shape)
        return blocked(*args, **kwargs)

    monkeypatch.setattr(attention, "blocked_attention", counted)
    monkeypatch.setattr(hardware, "blocked_attention_is_faster", lambda device, dtype: dtype == torch.bfloat16)
    return calls


def test_the_route_is_for_bfloat16_inference_only(blocked_calls):
    query, key, value = _qkv(dtype=torch.float32)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        attention.scaled_dot_product_attention(query.bfloat16(), key.bfloat16(), value.bfloat16())
    assert len(blocked_calls) == 1
    attention.scaled_dot_product_attention(query, key, value)  # float32: fused
    query.requires_grad_(True)
    attention.scaled_dot_product_attention(query.bfloat16(), key.bfloat16(), value.bfloat16())  # training: fused
    with torch.no_grad():
        boolean_mask = torch.ones(150, 150, dtype=torch.bool)
        attention.scaled_dot_product_attention(query.bfloat16(), key.bfloat16(), value.bfloat16(), boolean_mask)
    assert len(blocked_calls) == 1


def test_dinov2_attention_returns_what_transformers_sdpa_returns(blocked_calls):
    query, key, value = (t.bfloat16() for t in _qkv(dtype=torch.float32))
    module = torch.nn.Module()
    module.is_causal = False
    with torch.inference_mode():
        expected, _ = sdpa_attention_forward(module, query, key, value, None, scaling=0.25)
        output, weights = attention.dinov2_attention(module, query, key, value, None, scaling=0.25)
    assert len(blocked_calls) == 1 and weights is None
    assert output.shape == expected.shape == (2, 150, 3, 16) and output.is_contiguous()
    torch.testing.assert_close(output.float(), expected.float(), atol=0.02, rtol=0.02)


def test_the_backbone_and_the_adapter_take_the_route(blocked_calls):
    model = tiny_model()
    assert model.backbone.config._attn_implementation == attention.ATTENTION_IMPLEMENTATION
    pixels = torch.randn(1, 3, 64, 128, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        blocked = model(pixels, pixels.roll(-2, -1), num_iterations=1).predicted_disparity
    layers = model.config.backbone_config.num_hidden_layers
    assert len(blocked_calls) > layers  # every backbone layer up to the last hook, and the adapter's windows
    assert sum(shape[-2] == blocked_calls[0][-2] for shape in blocked_calls) >= max(model.backbone.out_indices)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        count = len(blocked_calls)
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(hardware, "blocked_attention_is_faster", lambda device, dtype: False)
            fused = model(pixels, pixels.roll(-2, -1), num_iterations=1).predicted_disparity
        assert len(blocked_calls) == count
    assert (blocked.float() - fused.float()).abs().mean() < 0.5
