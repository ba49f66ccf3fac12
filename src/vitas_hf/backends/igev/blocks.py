"""Convolution blocks of the IGEV-Stereo back end (module names follow IGEV-Stereo's so its weights map one to one)."""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

from ... import hardware


class Conv3d(nn.Conv3d):
    """
    `nn.Conv3d` that runs inference on oneDNN for every CPU volume. PyTorch sends a batch-1 volume with
    B * C * D * H <= 20480 (the hourglass's inner levels at inference) to its native `slow_conv3d` kernel, about 15x
    slower than oneDNN (1 x 16 x 24 x 32 x 64, 16 -> 16 channels, 2 threads: 37 ms against 2.4 ms), for the same
    sums.

    bfloat16 runs on oneDNN's bfloat16 kernels where this CPU computes bfloat16 natively
    ([`vitas_hf.hardware.native_bfloat16`]); elsewhere it is computed in float32 and rounded to bfloat16, the sums
    oneDNN's bfloat16 kernel accumulates in float32 (PyTorch's emulated bfloat16 kernel takes 12.4 s for that volume
    on an AVX2 CPU, float32 oneDNN 22 ms; oneDNN converts bfloat16 on AVX-512 without BF16), in training too.
    Training in float32 and other devices and dtypes keep `F.conv3d`; compiled, exported and traced graphs hold
    `aten.convolution`, the same sums: onnxscript 0.7 translates a bias-free `aten.conv3d` with a zero bias of shape
    (out_channels, 2), which ONNX Runtime refuses unless onnxscript's slow rewrite pass removes it.
    """

    def _conv_forward(self, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if hardware.is_tracing() and self.padding_mode == "zeros" and not isinstance(self.padding, str):
            no_padding = [0] * len(self.stride)
            return torch.ops.aten.convolution(
                input, weight, bias, self.stride, self.padding, self.dilation, False, no_padding, self.groups
            )
        if input.device.type != "cpu" or hardware.is_tracing():
            return super()._conv_forward(input, weight, bias)
        dtype = hardware.compute_dtype(input)
        if dtype == torch.bfloat16 and not hardware.native_bfloat16(input.device):
            return hardware.run_in_float32(self._cpu_forward, input, weight, bias)
        return self._cpu_forward(input.to(dtype), weight.to(dtype), None if bias is None else bias.to(dtype))

    def _cpu_forward(self, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        """oneDNN at inference where it takes the dtype and the padding; PyTorch's choice otherwise."""
        training = torch.is_grad_enabled() and (input.requires_grad or weight.requires_grad)
        plain = self.padding_mode == "zeros" and not isinstance(self.padding, str)
        onednn = input.dtype in (torch.float32, torch.bfloat16) and hardware.onednn_enabled()
        if training or not (plain and onednn):
            return super()._conv_forward(input, weight, bias)
        return torch.mkldnn_convolution(input, weight, bias, self.padding, self.stride, self.dilation, self.groups)


def convolution_memory_format(weight: torch.Tensor) -> torch.memory_format:
    """The layout a 2D convolution with `weight` computes in: channels-last if the weight is laid out so (and is not
    also contiguous, as a 1x1 or single-channel weight can be), else contiguous."""
    if weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous():
        return torch.channels_last
    return torch.contiguous_format


def concatenate_for_convolution(
    tensors: tuple[torch.Tensor, ...] | list[torch.Tensor], weight: torch.Tensor
) -> torch.Tensor:
    """
    `torch.cat(tensors, dim=1)` of (B, C_i, H, W) maps for a 2D convolution with `weight` to read: laid out as the
    weight is (channels-last or contiguous) and in the dtype the convolution computes in (autocast's, else the
    promoted dtype of the inputs). `torch.cat` gives a contiguous map when its inputs' layouts differ (a 1-channel
    disparity, an interpolated state), which a channels-last convolution then converts whole, and a float32 one
    where a float32 disparity joins bfloat16 features, which autocast then casts back: the same values, converted
    and cast once here instead, at each GRU step (docs/performance.md, "Where a pass goes, per operator").
    """
    if hardware.is_tracing():
        return torch.cat(tensors, dim=1)
    first = tensors[0]
    device_type = first.device.type
    if torch.amp.is_autocast_available(device_type) and torch.is_autocast_enabled(device_type):
        dtype = torch.get_autocast_dtype(device_type)
    else:
        dtype = functools.reduce(torch.promote_types, (tensor.dtype for tensor in tensors))
    if convolution_memory_format(weight) != torch.channels_last:
        return torch.cat([tensor.to(dtype) for tensor in tensors], dim=1)
    if torch.is_grad_enabled() and any(tensor.requires_grad for tensor in tensors):  # `out=` is not differentiable
        joined = torch.cat([tensor.to(dtype) for tensor in tensors], dim=1)
        return joined.contiguous(memory_format=torch.channels_last)
    batch, _, height, width = first.shape
    channels = sum(tensor.shape[1] for tensor in tensors)
    output = torch.empty(
        (batch, channels, height, width), dtype=dtype, device=first.device, memory_format=torch.channels_last
    )
    return torch.cat(tensors, dim=1, out=output)


def convolve_and_normalize(conv: nn.Module, norm: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """
    `norm(conv(x))`. At inference (no gradient) with a BatchNorm in eval mode after an `nn.Conv2d` / `nn.Conv3d`, the
    norm is folded into the convolution: its weight scaled by `gamma / sqrt(running_var + eps)` per output channel,
    its bias `beta - running_mean * scale` (plus the scaled conv bias), the same affine map in one pass over the
    output instead of two (61 BatchNorm calls in a released-size pass; docs/performance.md, "Where a pass goes, per
    operator"). Training, batch statistics, other norms and transposed convolutions run as they are.
    """
    foldable = (
        isinstance(norm, nn.modules.batchnorm._BatchNorm)
        and not norm.training
        and norm.running_var is not None
        and isinstance(conv, (nn.Conv2d, nn.Conv3d))
        and not torch.is_grad_enabled()
    )
    if not foldable:
        return norm(conv(x))
    scale = torch.rsqrt(norm.running_var + norm.eps)
    if norm.weight is not None:
        scale = scale * norm.weight
    shift = -norm.running_mean * scale
    if norm.bias is not None:
        shift = shift + norm.bias
    if conv.bias is not None:
        shift = shift + conv.bias * scale
    weight = conv.weight * scale.reshape(-1, *[1] * (conv.weight.dim() - 1))
    return conv._conv_forward(x, weight, shift)


class BasicConv(nn.Module):
    """
    A bias-free (transposed) 2D or 3D convolution, then a norm (BatchNorm, or InstanceNorm with `instance_norm`),
    then LeakyReLU.

    Args:
        instance_norm: InstanceNorm (no parameters) instead of BatchNorm.
        norm: apply the norm at all.
        relu: apply the LeakyReLU.
        **conv_kwargs: `kernel_size`, `stride`, `padding` of the convolution.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        deconv: bool = False,
        is_3d: bool = False,
        instance_norm: bool = False,
        norm: bool = True,
        relu: bool = True,
        **conv_kwargs,
    ):
        super().__init__()
        if is_3d:
            conv_class = nn.ConvTranspose3d if deconv else Conv3d
            norm_class = nn.InstanceNorm3d if instance_norm else nn.BatchNorm3d
        else:
            conv_class = nn.ConvTranspose2d if deconv else nn.Conv2d
            norm_class = nn.InstanceNorm2d if instance_norm else nn.BatchNorm2d
        self.conv = conv_class(in_channels, out_channels, bias=False, **conv_kwargs)
        self.norm = norm_class(out_channels) if norm else nn.Identity()
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = convolve_and_normalize(self.conv, self.norm, x)
        return F.leaky_relu(x) if self.relu else x


class Conv2x(nn.Module):
    """
    Upsampling by 2 with a 4x4 stride-2 transposed conv block, concatenation with a skip map of the target size,
    then a 3x3 conv block on the concatenation (width kept at twice the output width).
    """

    def __init__(self, in_channels: int, out_channels: int, instance_norm: bool = False):
        super().__init__()
        self.conv1 = BasicConv(
            in_channels, out_channels, deconv=True, instance_norm=instance_norm, kernel_size=4, stride=2, padding=1
        )
        self.conv2 = BasicConv(
            2 * out_channels, 2 * out_channels, instance_norm=instance_norm, kernel_size=3, stride=1, padding=1
        )

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, H, W), skip (B, C_out, 2H, 2W) -> (B, 2 C_out, 2H, 2W)."""
        x = self.conv1(x)
        if x.shape[-2:] != skip.shape[-2:]:
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
        return self.conv2(torch.cat((x, skip), dim=1))


class FeatureAtt(nn.Module):
    """Guided cost-volume excitation: a sigmoid gate computed from a 2D feature map scales the 3D cost volume."""

    def __init__(self, volume_channels: int, feature_channels: int):
        super().__init__()
        self.feat_att = nn.Sequential(
            BasicConv(feature_channels, feature_channels // 2, kernel_size=1, stride=1, padding=0),
            nn.Conv2d(feature_channels // 2, volume_channels, 1),
        )

    def forward(self, volume: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """volume (B, C_v, D, H, W), features (B, C_f, H, W) -> (B, C_v, D, H, W)."""
        return torch.sigmoid(self.feat_att(features)).unsqueeze(2) * volume


class ResidualBlock(nn.Module):
    """Two 3x3 convs with BatchNorm and ReLU, plus a (1x1 projected, when the shape changes) shortcut."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(out_channels, out_channels, kernel_size=3, padding=1)
        self.norm1 = nn.BatchNorm2d(out_channels)
        self.norm2 = nn.BatchNorm2d(out_channels)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # ReLUs in place and each name rebound as soon as its map is consumed: at full resolution (the context
        # network's first stage) every map held at once is 64 x H x W floats
        y = F.relu(convolve_and_normalize(self.conv1, self.norm1, x), inplace=True)
        y = F.relu(convolve_and_normalize(self.conv2, self.norm2, y), inplace=True)
        if self.downsample is not None:
            x = convolve_and_normalize(*self.downsample, x)
        return F.relu(x + y, inplace=True)
