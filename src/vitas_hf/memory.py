"""Memory of a ViTAStereo inference pass, estimated from the sizes before running, and the check that refuses passes
that would not fit.

The estimate adds up the tensors alive at each phase of the forward pass as this library computes them: the
backbone and the adapter here, the back end's phases by its own
[`~vitas_hf.backends.base.StereoBackend.estimate_memory`] (each back end's folder holds its terms). It takes the
largest phase and adds a margin for allocator overhead and the temporaries not counted one by one. It counts
activations only: the weights are already in memory when the check runs.
"""

from __future__ import annotations

import math

import torch

from .backends import BACKEND_CLASSES
from .backends.base import bytes_per_element
from .configuration_vitastereo import BACKBONE_STRIDE, ViTAStereoConfig

OVERHEAD = 1.3
"""Factor on the largest phase: allocator caching and fragmentation, temporaries not counted one by one. The
estimates against the measured first-pass peaks (float32, resident-set rise) are in docs/performance.md."""
WORKSPACE = 64 * 2**20
"""Bytes allocated on a first pass whatever the size: convolution workspaces, thread-local buffers."""


def estimate_inference_memory(
    config: ViTAStereoConfig, size: tuple[int, int], dtype: torch.dtype = torch.float32, batch_size: int = 1
) -> int:
    """
    Bytes of activation memory one inference forward pass needs (no weights, no gradients), for the back end
    `config.backend` names.

    Args:
        config: the model's configuration.
        size: padded input (height, width), multiples of `config.padding_multiple`.
        dtype: the compute dtype (the autocast or weight dtype); disparities and lookups stay float32.
        batch_size: stereo pairs per pass.

    Returns:
        The estimate in bytes; it grows with the input size.
    """
    height, width = size
    if height <= 0 or width <= 0:
        raise ValueError(f"the input size must be positive, got {height}x{width}")
    act, f32 = bytes_per_element(dtype), 4
    views = 2 * batch_size
    backbone = config.backbone_config

    # backbone: the hooked hidden states (the only ones it keeps), plus one block's working set
    tokens = (height // BACKBONE_STRIDE) * (width // BACKBONE_STRIDE) + 1
    hidden = views * tokens * backbone.hidden_size * act
    mlp_ratio = getattr(backbone, "mlp_ratio", 4)
    backbone_maps = len(config.backbone_config.out_indices) * hidden
    backbone_phase = backbone_maps + (4 + 2 * mlp_ratio) * hidden

    # adapter: per level the SDM map, the CAM's working set (q, k, v, messages, FFN of width 4 C on 2 C inputs),
    # and the additive masks of the shifted windows (three window-sized masks, float32 then the compute dtype)
    level_pixels = [(height // (4 * 2**level)) * (width // (4 * 2**level)) for level in range(4)]
    pyramid = sum(
        views * pixels * channels * act for pixels, channels in zip(level_pixels, config.sdm_channels, strict=True)
    )
    adapter_working = 0
    for pixels, channels, splits in zip(level_pixels, config.sdm_channels, config.cam_num_splits, strict=True):
        window = pixels // splits**2
        working = views * pixels * channels * (10 + 4 * config.cam_ffn_expansion) * act
        adapter_working = max(adapter_working, working + 3 * window * window * (f32 + act))
    sdm_hidden = views * level_pixels[0] * max(config.sdm_hidden_channels) * act
    adapter_phase = backbone_maps + pyramid + max(adapter_working, sdm_hidden)

    # the back end, which holds the pyramid throughout
    backend_phase = pyramid + BACKEND_CLASSES[config.backend].estimate_memory(config, size, dtype, batch_size)

    peak = max(backbone_phase, adapter_phase, backend_phase)
    return math.ceil(OVERHEAD * peak) + WORKSPACE


def available_memory(device: torch.device | str) -> int:
    """Bytes that a pass on `device` may use now: on CUDA the device's free memory plus what PyTorch's allocator holds
    cached but unused (reserved, not allocated), available RAM otherwise."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    import psutil

    return psutil.virtual_memory().available


def largest_fitting_side(
    config: ViTAStereoConfig, size: tuple[int, int], dtype: torch.dtype, limit: int, batch_size: int = 1
) -> int:
    """The longest side (a multiple of `config.padding_multiple`) to which shrinking `size` keeps the estimate under
    `limit` bytes; at least one padding multiple."""
    multiple = config.padding_multiple
    longest = max(size)
    side = longest - longest % multiple
    while side > multiple:
        if estimate_inference_memory(config, _shrunk(size, side, multiple), dtype, batch_size) <= limit:
            break
        side -= multiple
    return side


def _shrunk(size: tuple[int, int], side: int, multiple: int) -> tuple[int, int]:
    """`size` scaled so that its longest side is `side`, each side padded up to `multiple`."""
    scale = side / max(size)
    return tuple(max(multiple, math.ceil(length * scale / multiple) * multiple) for length in size)


def _gib(size: float) -> str:
    """Bytes in GiB, to one decimal, or two significant digits below 1 GiB (a limit of 0.01 GiB is not 0.0)."""
    gib = size / 2**30
    return f"{gib:.1f}" if gib >= 0.95 else f"{gib:.2g}"


class InsufficientMemoryError(MemoryError):
    """An inference pass whose memory estimate is over the limit; the message gives the estimate and the remedy."""


def check_inference_memory(
    config: ViTAStereoConfig,
    size: tuple[int, int],
    dtype: torch.dtype,
    limit: int,
    batch_size: int = 1,
) -> int:
    """
    Refuses a pass whose estimate is over `limit` bytes, with the estimate and a `max_size` that would fit.

    Args:
        size: padded input (height, width).

    Returns:
        The estimate in bytes.

    Raises:
        InsufficientMemoryError: the estimate is over `limit`.
    """
    estimate = estimate_inference_memory(config, size, dtype, batch_size)
    if estimate > limit:
        multiple = config.padding_multiple
        side = largest_fitting_side(config, size, dtype, limit, batch_size)
        if estimate_inference_memory(config, _shrunk(size, side, multiple), dtype, batch_size) <= limit:
            remedy = f"shrink it with max_size={side} (--max-size {side}), use a smaller batch, or raise the limit"
        else:
            smaller_batch = "use a smaller batch or " if batch_size > 1 else ""
            remedy = (
                f"no smaller input fits either ({multiple}x{multiple} is the smallest): {smaller_batch}raise the limit"
            )
        dtype_name = str(dtype).removeprefix("torch.")
        raise InsufficientMemoryError(
            f"a {size[0]}x{size[1]} input (padded) in {dtype_name} with batch size {batch_size} needs about "
            f"{_gib(estimate)} GiB, more than the {_gib(limit)} GiB allowed: {remedy} (memory_limit / --memory-limit)"
        )
    return estimate


__all__ = [
    "InsufficientMemoryError",
    "available_memory",
    "check_inference_memory",
    "estimate_inference_memory",
    "largest_fitting_side",
]
