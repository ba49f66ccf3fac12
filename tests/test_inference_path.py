"""The inference shortcuts of the forward pass: BatchNorms folded into their convolutions, DINOv2's GELU in place,
the GRU's concatenations made in their convolution's layout and dtype. Each gives the values of the plain path, and
the first two step aside where a gradient or batch statistics are needed."""

from __future__ import annotations

from unittest import mock

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from tests.helpers import tiny_model
from vitas_hf.backbone import InPlaceGELU
from vitas_hf.backends.igev.blocks import (
    BasicConv,
    ResidualBlock,
    concatenate_for_convolution,
    convolve_and_normalize,
)


def randomise_statistics(module: nn.Module) -> nn.Module:
    """BatchNorms with running statistics and affine parameters away from their initial values."""
    generator = torch.Generator().manual_seed(0)
    for norm in module.modules():
        if isinstance(norm, nn.modules.batchnorm._BatchNorm):
            channels = norm.num_features
            norm.running_mean.copy_(torch.rand(channels, generator=generator) - 0.5)
            norm.running_var.copy_(torch.rand(channels, generator=generator) + 0.5)
            with torch.no_grad():
                norm.weight.copy_(torch.rand(channels, generator=generator) + 0.5)
                norm.bias.copy_(torch.rand(channels, generator=generator) - 0.5)
    return module


@pytest.mark.parametrize(
    "conv, shape",
    [
        (nn.Conv2d(6, 8, 3, padding=1, bias=False), (2, 6, 12, 16)),
        (nn.Conv2d(6, 8, 3, padding=1, stride=2), (1, 6, 12, 16)),
        (nn.Conv3d(4, 8, 3, padding=1, bias=False), (1, 4, 6, 8, 10)),
    ],
)
def test_folded_batch_norm_gives_the_convolution_then_the_norm(conv, shape):
    norm = randomise_statistics(nn.BatchNorm2d(8) if conv.weight.dim() == 4 else nn.BatchNorm3d(8)).eval()
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected = norm(conv(x))
        with mock.patch.object(F, "batch_norm", side_effect=AssertionError("not folded")):
            folded = convolve_and_normalize(conv, norm, x)
    torch.testing.assert_close(folded, expected, rtol=1e-5, atol=1e-5)


def test_batch_norm_is_not_folded_in_training_or_with_gradients():
    conv, norm = nn.Conv2d(3, 4, 3, padding=1), randomise_statistics(nn.BatchNorm2d(4))
    x = torch.randn(2, 3, 8, 8)
    with mock.patch.object(F, "batch_norm", wraps=F.batch_norm) as batch_norm:
        with torch.no_grad():
            convolve_and_normalize(conv, norm, x)  # training: batch statistics
        norm.eval()
        output = convolve_and_normalize(conv, norm, x)  # eval with gradients (frozen BatchNorms in fine-tuning)
    assert batch_norm.call_count == 2
    output.sum().backward()
    assert norm.weight.grad is not None and conv.weight.grad is not None


def test_the_context_blocks_fold_their_norms_at_inference():
    block = randomise_statistics(ResidualBlock(8, 16, stride=2)).eval()
    conv = randomise_statistics(BasicConv(4, 8, is_3d=True, kernel_size=3, padding=1)).eval()
    x, volume = torch.randn(1, 8, 16, 16), torch.randn(1, 4, 6, 8, 8)
    expected = block(x).detach(), conv(volume).detach()
    with torch.no_grad(), mock.patch.object(F, "batch_norm", side_effect=AssertionError("not folded")):
        folded = block(x), conv(volume)
    for actual, wanted in zip(folded, expected, strict=True):
        torch.testing.assert_close(actual, wanted, rtol=1e-5, atol=1e-5)


def test_in_place_gelu_gives_gelu_and_keeps_gradients():
    x = torch.randn(2, 5, 16)
    expected = F.gelu(x)
    with torch.no_grad():
        output = InPlaceGELU()(x)
    assert output.data_ptr() == x.data_ptr() and torch.equal(output, expected)
    leaf = torch.randn(2, 5, 16, requires_grad=True)
    output = InPlaceGELU()(leaf)
    assert output.data_ptr() != leaf.data_ptr()
    output.sum().backward()
    torch.testing.assert_close(leaf.grad, torch.autograd.grad(F.gelu(leaf).sum(), leaf)[0])


def test_the_backbone_mlps_take_the_in_place_gelu():
    model = tiny_model()
    activations = [layer.mlp.activation_fn for layer in model.backbone.encoder.layer]
    assert activations and all(isinstance(activation, InPlaceGELU) for activation in activations)


@pytest.mark.parametrize("channels_last", [False, True])
def test_concatenations_for_a_convolution_take_its_layout_and_compute_dtype(channels_last):
    weight = torch.randn(4, 9, 3, 3)
    if channels_last:
        weight = weight.to(memory_format=torch.channels_last)
    features = torch.randn(1, 8, 6, 10).to(memory_format=torch.channels_last).bfloat16()
    disparity = torch.randn(1, 1, 6, 10)  # float32, both layouts at once
    with torch.autocast("cpu", dtype=torch.bfloat16):
        joined = concatenate_for_convolution((features, disparity), weight)
    assert joined.dtype == torch.bfloat16
    assert torch.equal(joined, torch.cat((features, disparity.bfloat16()), dim=1))
    assert joined.is_contiguous(memory_format=torch.channels_last) == channels_last
    plain = concatenate_for_convolution((features.float(), disparity), weight)  # no autocast: the promoted dtype
    assert plain.dtype == torch.float32 and torch.equal(plain, torch.cat((features.float(), disparity), dim=1))


def test_channels_last_concatenations_stay_differentiable():
    """Fine-tuning with channels-last weights (`finetune_kitti.py --channels_last`) back-propagates through them."""
    weight = torch.randn(4, 9, 3, 3).to(memory_format=torch.channels_last)
    features = torch.randn(1, 8, 6, 10, requires_grad=True)
    joined = concatenate_for_convolution((features, torch.randn(1, 1, 6, 10)), weight)
    assert joined.is_contiguous(memory_format=torch.channels_last)
    joined.sum().backward()
    assert torch.equal(features.grad, torch.ones_like(features))
