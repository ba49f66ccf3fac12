"""Memory of a ViTAStereo inference pass, estimated from the sizes before running, and the check that refuses passes
that would not fit.

The estimate adds up the tensors alive at each phase of the forward pass (backbone, adapter, cost volume,
context network, iterations, upsampling) as this library computes them, takes the largest phase and adds a margin for allocator
overhead and the temporaries not counted one by one. It counts activations only: the weights are already in memory
when the check runs. It follows the IGEV-Stereo back end; other back ends get the backbone and adapter terms plus
IGEV's as an approximation.
"""

from __future__ import annotations

import math

import torch

from .configuration_vitastereo import ViTAStereoConfig

OVERHEAD = 1.3
"""Factor on the largest phase: allocator caching and fragmentation, temporaries not counted one by one. Set so that
the estimate covers the measured first-pass peaks (float32, resident-set rise): released sizes at 384x1280 748 MiB
(estimate 961 MiB), tiny test model 213 MiB at 256x512 and 811 MiB at 512x1024 (estimates 274 and 903 MiB)."""
WORKSPACE = 64 * 2**20
"""Bytes allocated on a first pass whatever the size: convolution workspaces, thread-local buffers."""
GEOMETRY_CHANNELS = 8  # the IGEV geometry volume's width
STEM_CHANNELS = (32, 48)
CONTEXT_CHANNELS = 64  # width of the context network's full-resolution stage
UPSAMPLING_NEIGHBOURS = 9


def _bytes_per_element(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def estimate_inference_memory(
    config: ViTAStereoConfig, size: tuple[int, int], dtype: torch.dtype = torch.float32, batch_size: int = 1
) -> int:
    """
    Bytes of activation memory one inference forward pass needs (no weights, no gradients).

    The back-end terms model IGEV-Stereo's back end only. For `backend="crestereo"` (local correlations) they
    over-estimate; for `backend="gmstereo"` they are not a bound: its global propagation at 1/8 attends over every
    pair of 1/8 pixels, which grows with the square of the pixel count and is not modelled here.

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
    act, f32 = _bytes_per_element(dtype), 4
    views = 2 * batch_size
    backbone = config.backbone_config

    # backbone: the hooked hidden states (the only ones it keeps), plus one block's working set
    tokens = (height // 16) * (width // 16) + 1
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

    # back end at 1/4: stems, the matching features, the group-wise volume through the 3D hourglass, the float32
    # geometry volume and its lookup pyramid, the all-pairs row correlation pyramid
    quarter_height, quarter_width = height // 4, width // 4
    quarter = batch_size * quarter_height * quarter_width
    disparities = config.max_disparity // 4
    stems = views * (STEM_CHANNELS[0] * 4 + STEM_CHANNELS[1]) * quarter * act / batch_size
    matching = 3 * views * (config.sdm_channels[0] + STEM_CHANNELS[1]) * quarter * act / batch_size
    volume = quarter * disparities * GEOMETRY_CHANNELS
    pyramid_factor = sum(0.5**level for level in range(config.igev_correlation_levels))
    lookup = pyramid_factor * (volume * f32 + quarter * quarter_width * f32)
    cost_phase = pyramid + stems + matching + volume * max(config.igev_correlation_groups, GEOMETRY_CHANNELS) * act / 2
    cost_phase += 3 * volume * act + volume * f32 + lookup

    # context network on the left image, run before the cost volume: its full-resolution stage holds three maps at
    # once; counted as five for the convolutions' scratch and the allocator, as the measured peaks of the tiny model
    # (whose largest phase this is) show
    context_phase = pyramid + 5 * CONTEXT_CHANNELS * batch_size * height * width * act

    # iterations: context biases and states at three scales, the looked-up features and one GRU step's temporaries
    hidden_dims = config.igev_hidden_dims
    context = sum(4 * dim * quarter / 4**level * act for level, dim in enumerate(hidden_dims))
    cost_phase += context
    geometry_channels = config.igev_correlation_levels * (2 * config.igev_correlation_radius + 1) * (1 + 8)
    step = quarter * (2 * geometry_channels * f32 + 8 * max(hidden_dims) * act + 256 * act)
    iteration_phase = pyramid + stems + lookup + context + step

    # upsampling to full size: the mask logits, their float32 softmax and the gathered neighbours
    full = batch_size * height * width
    upsampling = full * UPSAMPLING_NEIGHBOURS * (act + 3 * f32) + views * 2 * STEM_CHANNELS[0] * full / 4 * act
    upsampling_phase = iteration_phase - step + upsampling

    peak = max(backbone_phase, adapter_phase, cost_phase, context_phase, iteration_phase, upsampling_phase)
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
        scale = side / longest
        scaled = tuple(max(multiple, math.ceil(s * scale / multiple) * multiple) for s in size)
        if estimate_inference_memory(config, scaled, dtype, batch_size) <= limit:
            break
        side -= multiple
    return side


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
        side = largest_fitting_side(config, size, dtype, limit, batch_size)
        dtype_name = str(dtype).removeprefix("torch.")
        raise InsufficientMemoryError(
            f"a {size[0]}x{size[1]} input (padded) in {dtype_name} with batch size {batch_size} needs about "
            f"{estimate / 2**30:.1f} GiB, more than the {limit / 2**30:.1f} GiB allowed: shrink it with "
            f"max_size={side} (--max-size {side}), use a smaller batch, or raise the limit (memory_limit / "
            "--memory-limit)"
        )
    return estimate


__all__ = [
    "InsufficientMemoryError",
    "available_memory",
    "check_inference_memory",
    "estimate_inference_memory",
    "largest_fitting_side",
]
