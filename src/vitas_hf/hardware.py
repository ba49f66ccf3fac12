"""
What this process's devices compute natively, asked once per process: every kernel route that depends on the
hardware, and `dtype="auto"`, decide here.

Four questions, each with PyTorch's own kernels as the answer where the hardware says no:

- [`onednn_bfloat16`]: does oneDNN run bfloat16 convolutions on this CPU (AVX-512 BW/VL/DQ, AVX-NE-CONVERT or
  AMX)? Where it does not, `torch.mkldnn_convolution` raises for bfloat16, and PyTorch emulates bfloat16 in its own
  kernels, many times slower than float32 (docs/performance.md). It is one half
  of [`native_bfloat16`]: where oneDNN has bfloat16 only by conversion, bfloat16 convolutions take the float32
  route below too.
- [`native_bfloat16`]: does the device compute bfloat16 natively, so that it is faster than float32 (CUDA with
  bfloat16, CPUs with AMX or AVX-512 BF16)? `dtype="auto"` picks bfloat16 only there.
- [`prefers_channels_last`]: which weight layout runs a dtype's convolutions fastest.
- [`blocked_attention_is_faster`]: whether attention runs faster outside PyTorch's fused kernel.

Where bfloat16 is not native, [`bfloat16_fallbacks`] runs every bfloat16 convolution of a forward pass in float32
and rounds its output to bfloat16 ([`Float32Convolutions`]): the sums oneDNN's bfloat16 kernels accumulate in float32,
without the emulation. That holds where oneDNN has no bfloat16 and where it has bfloat16 only by conversion, on
AVX-512 without BF16 instructions (the times of either route, by processor, are in docs/performance.md).

Tests patch these functions (module attributes, looked up at each call) to run both sides of every choice on any
machine.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

EMULATED_BFLOAT16_SLOWDOWN = 1.25
"""Whole-pass time in bfloat16 over float32 on a CPU without native bfloat16, with the float32 convolution fallback,
as the warning of an explicit bfloat16 says it: the largest of the ratios measured in docs/performance.md."""

DTYPE_NAMES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@functools.cache
def onednn_bfloat16() -> bool:
    """oneDNN runs bfloat16 convolutions on this CPU (else `torch.mkldnn_convolution` raises for bfloat16)."""
    return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


@functools.cache
def cpu_native_bfloat16() -> bool:
    """The CPU has bfloat16 arithmetic: AMX tiles or AVX-512 BF16 (x86; other CPUs are not measured, so no)."""
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


@functools.cache
def cuda_native_bfloat16() -> bool:
    """The current CUDA device computes bfloat16 natively (Ampere and newer), not by emulation."""
    return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)


def native_bfloat16(device: torch.device | str) -> bool:
    """The device computes bfloat16 natively, where it is measured faster than float32."""
    device_type = torch.device(device).type
    if device_type == "cpu":
        return cpu_native_bfloat16() and onednn_bfloat16()
    return device_type == "cuda" and cuda_native_bfloat16()


def onednn_enabled() -> bool:
    """oneDNN is built in and not switched off (`torch.backends.mkldnn.flags(enabled=False)`)."""
    return torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled


def avx512_bfloat16_without_amx() -> bool:
    """The CPU class of AMD Zen 4 and Zen 5: AVX-512 BF16 instructions, no AMX tiles."""
    return bool(torch.cpu._is_avx512_bf16_supported() and not torch.cpu._is_amx_tile_supported())


def prefers_channels_last(device: torch.device | str, dtype: torch.dtype) -> bool:
    """
    Channels-last convolution weights run faster: bfloat16 on a CPU that computes it natively, with AMX (a whole pass
    about 1.2x faster) and with AVX-512 BF16 alone (AMD Zen 5: 4-9% less CPU time per pass since the GRU's
    concatenations follow the weights' layout); float32 on AVX-512 BF16 without AMX (AMD Zen 5, 2 threads: a
    released-size pass 1.19x / 1.27x faster at 256 x 512 / 384 x 1280, the shipped model 1.14-1.22x at 256 x 512).
    float32 stays contiguous on the other CPU classes, where it was last measured slower channels-last (AMX 3%, Zen 1
    2.3%), and so do bfloat16 convolutions that run in float32 ([`bfloat16_fallbacks`]); measured per machine class
    in docs/performance.md.
    """
    if torch.device(device).type != "cpu":
        return False
    if dtype == torch.bfloat16:
        return native_bfloat16(device)
    return dtype == torch.float32 and avx512_bfloat16_without_amx()


def blocked_attention_is_faster(device: torch.device | str, dtype: torch.dtype) -> bool:
    """
    Attention runs faster as matrix products and a softmax over blocks of queries ([`vitas_hf.attention`]) than in
    PyTorch's fused CPU kernel: bfloat16 on a CPU with AVX-512 BF16 but no AMX. There the fused (flash) kernel
    computes bfloat16 no faster than float32, while oneDNN's bfloat16 matrix products run natively: AMD Zen 5, DINOv2's
    attention at 256 x 512 (2 x 16 heads x 513 tokens x 64), 1 thread, 52 ms fused (float32: 50 ms) against 21 ms
    blocked (docs/performance.md, "Against the released code, per operator"). With AMX the fused kernel takes its
    tiles; float32 runs fastest fused.
    """
    return (
        torch.device(device).type == "cpu"
        and dtype == torch.bfloat16
        and native_bfloat16(device)
        and avx512_bfloat16_without_amx()
    )


def is_tracing() -> bool:
    """Inside torch.compile, torch.export or TorchScript: graphs keep the plain operators."""
    return (
        torch.compiler.is_compiling()
        or torch.compiler.is_exporting()
        or torch.jit.is_tracing()
        or torch.jit.is_scripting()
    )


def compute_dtype(tensor: torch.Tensor) -> torch.dtype:
    """The dtype an autocast-eligible operator on `tensor` computes in: autocast's where it is on, else the tensor's."""
    device_type = tensor.device.type
    if torch.amp.is_autocast_available(device_type) and torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return tensor.dtype


def autocast_off(tensor: torch.Tensor) -> contextlib.AbstractContextManager:
    """Autocast switched off on `tensor`'s device, for a step that must compute in its inputs' dtype; nothing to
    switch where the device has no autocast (`torch.autocast` refuses such a device, e.g. the meta device that counts
    FLOPs)."""
    device_type = tensor.device.type
    if torch.amp.is_autocast_available(device_type):
        return torch.autocast(device_type, enabled=False)
    return contextlib.nullcontext()


def run_in_float32(function: Callable[..., torch.Tensor], *args: Any, **kwargs: Any) -> torch.Tensor:
    """`function` on float32 copies of the floating-point tensors among its arguments, autocast off, its output
    rounded to bfloat16 (differentiable)."""

    def widen(value: Any) -> Any:
        return value.float() if isinstance(value, torch.Tensor) and value.is_floating_point() else value

    with torch.autocast("cpu", enabled=False):
        output = function(*map(widen, args), **{name: widen(value) for name, value in kwargs.items()})
    return output.to(torch.bfloat16)


class Float32Convolutions(TorchFunctionMode):
    """While active, a bfloat16 convolution on the CPU (bfloat16 inputs, or autocast to bfloat16) runs as
    [`run_in_float32`]; every other operator runs as it is."""

    CONVOLUTIONS = frozenset(
        {F.conv1d, F.conv2d, F.conv3d, F.conv_transpose1d, F.conv_transpose2d, F.conv_transpose3d}
    )

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in self.CONVOLUTIONS and args[0].device.type == "cpu" and compute_dtype(args[0]) == torch.bfloat16:
            return run_in_float32(func, *args, **kwargs)
        return func(*args, **kwargs)


def bfloat16_fallbacks(device: torch.device | str, weight_dtype: torch.dtype) -> contextlib.AbstractContextManager:
    """
    [`Float32Convolutions`] for a forward pass that would run bfloat16 convolutions (bfloat16 weights, or autocast
    to bfloat16) on a CPU without native bfloat16: without oneDNN bfloat16 PyTorch emulates it, and oneDNN's
    bfloat16 kernels on AVX-512 without BF16 instructions convert it, slower than float32 (docs/performance.md). A
    no-op on CPUs with native bfloat16, on other devices and while tracing.
    """
    device = torch.device(device)
    if device.type != "cpu" or native_bfloat16(device) or is_tracing():
        return contextlib.nullcontext()
    autocast = torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
    return Float32Convolutions() if autocast or weight_dtype == torch.bfloat16 else contextlib.nullcontext()


def auto_dtype(device: torch.device | str) -> tuple[torch.dtype, str]:
    """The compute dtype `"auto"` means on `device`, and why, e.g. `(torch.float32, "this CPU has no native
    bfloat16")`."""
    device = torch.device(device)
    if native_bfloat16(device):
        return torch.bfloat16, f"this {_device_name(device)} computes bfloat16 natively"
    return torch.float32, f"this {_device_name(device)} has no native bfloat16"


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device | str) -> torch.dtype:
    """
    The compute dtype for a `dtype` option: `"auto"` (or None) by [`auto_dtype`], else the named dtype.
    """
    if dtype is None or dtype == "auto":
        return auto_dtype(device)[0]
    if isinstance(dtype, str):
        if dtype not in DTYPE_NAMES:
            raise ValueError(f"dtype must be one of auto, {', '.join(DTYPE_NAMES)}; got {dtype!r}")
        dtype = DTYPE_NAMES[dtype]
    if dtype not in DTYPE_NAMES.values():
        raise ValueError(f"dtype must be torch.float32, torch.bfloat16 or torch.float16, got {dtype}")
    return dtype


def warn_if_emulated(dtype: torch.dtype, device: torch.device | str) -> None:
    """Warns once per process when bfloat16 is to run on a CPU that emulates it (slower than float32)."""
    if dtype == torch.bfloat16 and torch.device(device).type == "cpu" and not native_bfloat16(device):
        _warn_emulated_bfloat16()


def describe_auto_dtype(device: torch.device | str) -> str:
    """One line for a command to print: `dtype: float32 (this CPU has no native bfloat16)`."""
    dtype, reason = auto_dtype(device)
    return f"dtype: {str(dtype).removeprefix('torch.')} ({reason})"


@functools.cache
def _warn_emulated_bfloat16() -> None:
    warnings.warn(
        "bfloat16 on this CPU runs emulated (no AMX or AVX-512 BF16): expect a pass about "
        f"{EMULATED_BFLOAT16_SLOWDOWN:g}x slower than float32 (docs/performance.md); dtype='auto' picks float32 here",
        UserWarning,
        stacklevel=4,
    )


def _device_name(device: torch.device) -> str:
    return "CPU" if device.type == "cpu" else f"{device.type.upper()} device"


__all__ = [
    "avx512_bfloat16_without_amx",
    "Float32Convolutions",
    "auto_dtype",
    "autocast_off",
    "bfloat16_fallbacks",
    "blocked_attention_is_faster",
    "compute_dtype",
    "describe_auto_dtype",
    "is_tracing",
    "native_bfloat16",
    "onednn_bfloat16",
    "onednn_enabled",
    "prefers_channels_last",
    "resolve_dtype",
    "run_in_float32",
    "warn_if_emulated",
]
