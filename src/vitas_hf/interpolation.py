"""PyTorch's bilinear and bicubic interpolation written as gathers and matrices of weights.

`F.interpolate` has two problems for export: under `torch.export` a scale factor is fixed to the traced one, and
ONNX's `Resize` computes source coordinates with other float32 roundings than PyTorch (2.6e-5 relative apart on
noise at a 14/16 resize, which random-weight GRU iterations amplify past 1e-3 px). These functions compute the
weights PyTorch's CPU kernels compute, from the sizes, with elementwise operations that every runtime rounds alike.
"""

from __future__ import annotations

import torch

BICUBIC_A = -0.75  # the cubic convolution coefficient of PyTorch's (and OpenCV's) bicubic interpolation


def _linear_taps(
    output_size: int, input_size: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lower and upper source index and their weights per output position, `align_corners=True`, as PyTorch."""
    scale = (input_size - 1) / (output_size - 1) if output_size > 1 else 0.0
    source = torch.arange(output_size, dtype=torch.float32, device=device) * scale
    lower = source.floor().clamp(max=input_size - 1)
    upper_weight = (source - lower).clamp(0, 1)
    lower = lower.long()
    upper = (lower + 1).clamp(max=input_size - 1)
    return lower, upper, 1 - upper_weight, upper_weight


def resize_bilinear(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """
    `F.interpolate(x, size, mode="bilinear", align_corners=True)`: along the width, then the height, each output is
    `w0 * x[lower] + w1 * x[upper]`, computed in float32.

    Args:
        x: (N, C, H, W).
        size: output (height, width).

    Returns:
        (N, C, height, width) in the dtype of `x`.
    """
    dtype = x.dtype
    x = x.float()
    lower, upper, lower_weight, upper_weight = _linear_taps(size[1], x.shape[-1], x.device)
    x = x.index_select(-1, lower) * lower_weight + x.index_select(-1, upper) * upper_weight
    lower, upper, lower_weight, upper_weight = _linear_taps(size[0], x.shape[-2], x.device)
    x = x.index_select(-2, lower) * lower_weight[:, None] + x.index_select(-2, upper) * upper_weight[:, None]
    return x.to(dtype)


def bicubic_interpolation_matrix(
    output_size: int, input_size: int, scale_factor: float, device: torch.device | None = None
) -> torch.Tensor:
    """
    The weights of `F.interpolate(..., scale_factor=scale_factor, mode="bicubic", align_corners=False)` along one
    axis, as a matrix: `resized = matrix @ values` along that axis. The scale factor may be symbolic under
    `torch.export`, where `F.interpolate` would fix it to the traced one.

    Returns:
        (output_size, input_size) float32 matrix; each row holds the four cubic-convolution weights of its output
        position, taps beyond the border clamped to the edge as PyTorch does.
    """
    # PyTorch's source index: (i + 0.5) / scale - 0.5, with 1 / scale rounded to float32 first
    source = (torch.arange(output_size, dtype=torch.float32, device=device) + 0.5) * (1 / scale_factor) - 0.5
    index = source.floor().clamp(max=input_size - 1)
    t = (source - index).clamp(0, 1)

    def near(x: torch.Tensor) -> torch.Tensor:  # the kernel for distances in [0, 1]
        return ((BICUBIC_A + 2) * x - (BICUBIC_A + 3)) * x * x + 1

    def far(x: torch.Tensor) -> torch.Tensor:  # the kernel for distances in [1, 2]
        return ((BICUBIC_A * x - 5 * BICUBIC_A) * x + 8 * BICUBIC_A) * x - 4 * BICUBIC_A

    weights = torch.stack((far(t + 1), near(t), near(1 - t), far(2 - t)), dim=1)  # (output_size, 4)
    taps = (index.long()[:, None] + torch.arange(-1, 3, device=device)).clamp(0, input_size - 1)  # (output_size, 4)
    one_hot = (taps[:, :, None] == torch.arange(input_size, device=device)).to(weights.dtype)
    return (weights[:, :, None] * one_hot).sum(1)  # (output_size, input_size)


__all__ = [
    "BICUBIC_A",
    "bicubic_interpolation_matrix",
    "resize_bilinear",
]
