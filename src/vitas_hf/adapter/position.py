"""The DETR-style sine position embedding shared by the CAM and the PAFM."""

from __future__ import annotations

import functools
import math

import torch

CACHED_SIZES = 32


def sine_position_embedding(
    height: int, width: int, channels: int, device: torch.device | None = None, temperature: float = 10000.0
) -> torch.Tensor:
    """
    Normalised 2D sine position embedding of a `height` x `width` grid.

    The first `channels // 2` channels encode the row and the rest the column, each as interleaved sine and cosine
    of the position scaled to (0, 2 pi] (DETR's `PositionEmbeddingSine(normalize=True)`).

    Returns:
        (channels, height, width) float32 tensor. For concrete sizes outside tracing it is built once per size and
        device and shared (never write to it); under `torch.compile` / `torch.export` it is computed in the graph.
    """
    concrete = all(type(size) is int for size in (height, width, channels))
    if concrete and not torch.compiler.is_compiling():
        return _cached_embedding(height, width, channels, torch.device(device or "cpu"), temperature)
    return _embedding(height, width, channels, device, temperature)


@functools.lru_cache(maxsize=CACHED_SIZES)
def _cached_embedding(
    height: int, width: int, channels: int, device: torch.device, temperature: float
) -> torch.Tensor:
    # a normal tensor even when first asked for under inference_mode, so that autograd may use it later
    with torch.inference_mode(False), torch.no_grad():
        return _embedding(height, width, channels, device, temperature)


def _embedding(
    height: int, width: int, channels: int, device: torch.device | None, temperature: float
) -> torch.Tensor:
    if channels % 4:
        raise ValueError(f"the sine position embedding needs a channel count divisible by 4, got {channels}")
    num_features = channels // 2
    eps, scale = 1e-6, 2 * math.pi
    rows = torch.arange(1, height + 1, dtype=torch.float32, device=device) / (height + eps) * scale
    cols = torch.arange(1, width + 1, dtype=torch.float32, device=device) / (width + eps) * scale
    frequencies = torch.arange(num_features, dtype=torch.float32, device=device)
    frequencies = temperature ** (2 * (frequencies // 2) / num_features)

    def encode(positions: torch.Tensor) -> torch.Tensor:  # (N,) -> (N, num_features)
        angles = positions[:, None] / frequencies
        return torch.stack((angles[:, 0::2].sin(), angles[:, 1::2].cos()), dim=-1).flatten(1)

    row_features = encode(rows).t()[:, :, None].expand(num_features, height, width)
    col_features = encode(cols).t()[:, None, :].expand(num_features, height, width)
    return torch.cat((row_features, col_features), dim=0)


__all__ = [
    "CACHED_SIZES",
    "sine_position_embedding",
]
