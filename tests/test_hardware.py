"""The hardware-dependent choices (`vitas_hf.hardware`) on both sides, whatever this machine has: each capability
patched to absent and to present, and the choices that follow it (dtype "auto", the weight layout, the warning)."""

from __future__ import annotations

import warnings

import pytest
import torch

from tests.helpers import tiny_model
from vitas_hf import hardware


@pytest.fixture
def cpu_bfloat16(monkeypatch):
    """Sets whether the CPU computes bfloat16 natively (AMX or AVX-512 BF16, with oneDNN's kernels)."""

    def set_native(native: bool) -> None:
        monkeypatch.setattr(hardware, "cpu_native_bfloat16", lambda: native)
        monkeypatch.setattr(hardware, "onednn_bfloat16", lambda: native)

    return set_native


@pytest.mark.parametrize("native", [False, True])
def test_auto_dtype_is_bfloat16_only_where_the_cpu_computes_it_natively(cpu_bfloat16, native):
    cpu_bfloat16(native)
    expected = torch.bfloat16 if native else torch.float32
    assert hardware.auto_dtype("cpu")[0] == expected
    assert hardware.resolve_dtype("auto", "cpu") == hardware.resolve_dtype(None, "cpu") == expected
    line = hardware.describe_auto_dtype("cpu")
    assert line == (
        "dtype: bfloat16 (this CPU computes bfloat16 natively)"
        if native
        else "dtype: float32 (this CPU has no native bfloat16)"
    )
    assert hardware.resolve_dtype("float32", "cpu") == torch.float32  # a named dtype is taken as it is
    assert hardware.resolve_dtype(torch.bfloat16, "cpu") == torch.bfloat16


def test_avx512_without_bf16_instructions_stays_float32_and_convolves_bfloat16_in_float32(monkeypatch):
    """oneDNN computes bfloat16 on AVX-512 BW/VL/DQ by conversion, 2.4x slower than float32 on an Ice Lake Xeon (the
    float32 fallback 1.05x): auto keeps float32, and an asked-for bfloat16 convolves in float32, contiguous."""
    monkeypatch.setattr(hardware, "onednn_bfloat16", lambda: True)
    monkeypatch.setattr(hardware, "cpu_native_bfloat16", lambda: False)
    assert hardware.auto_dtype("cpu")[0] == torch.float32
    assert not hardware.prefers_channels_last("cpu", torch.bfloat16)
    with hardware.bfloat16_fallbacks("cpu", torch.bfloat16) as mode:
        assert isinstance(mode, hardware.Float32Convolutions)


@pytest.mark.parametrize("native", [False, True])
def test_auto_dtype_on_cuda_follows_the_device(monkeypatch, native):
    monkeypatch.setattr(hardware, "cuda_native_bfloat16", lambda: native)
    assert hardware.auto_dtype("cuda")[0] == (torch.bfloat16 if native else torch.float32)
    assert hardware.auto_dtype("cuda:1")[1].startswith("this CUDA device")
    assert not hardware.prefers_channels_last("cuda", torch.bfloat16)


# Every CPU class the library tells apart, by what PyTorch reports on it, with the whole-pass time of bfloat16 over
# float32 measured there (docs/performance.md, "What runs where"; for classes where `auto` is float32, the time of an
# asked-for bfloat16), the layouts measured fastest for bfloat16 and for float32, and whether bfloat16 attention runs
# faster blocked than in PyTorch's fused kernel (measured on the AMD Zen 5; elsewhere the fused kernel is kept).
CPU_CLASSES = {
    # class: (AMX, AVX-512 BF16, oneDNN bfloat16), bfloat16 time / float32 time, channels-last (bfloat16, float32),
    # blocked attention
    "x86 with AMX (Intel Sapphire Rapids)": ((True, True, True), 1 / 3.0, (True, False), False),
    "x86 with AVX-512 BF16, no AMX (AMD Zen 5)": ((False, True, True), 1 / 2.0, (True, True), True),
    "x86 with AVX-512, no BF16 (Intel Ice Lake)": ((False, False, True), 1.19, (False, False), False),
    "x86 with AVX2 only (AMD Zen 1)": ((False, False, False), 1.25, (False, False), False),
}


@pytest.mark.parametrize("name", CPU_CLASSES)
def test_auto_and_the_layout_follow_the_measurements_of_each_cpu_class(monkeypatch, name):
    (amx, avx512_bf16, onednn), bfloat16_over_float32, (channels_last, float32_channels_last), blocked_attention = (
        CPU_CLASSES[name]
    )
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(hardware, "cpu_native_bfloat16", hardware.cpu_native_bfloat16.__wrapped__)
    monkeypatch.setattr(hardware, "onednn_bfloat16", lambda: onednn)
    dtype = hardware.auto_dtype("cpu")[0]
    assert dtype == (torch.bfloat16 if bfloat16_over_float32 < 1 else torch.float32)  # never slower than float32
    assert hardware.prefers_channels_last("cpu", torch.bfloat16) == channels_last
    assert hardware.prefers_channels_last("cpu", torch.float32) == float32_channels_last
    assert hardware.blocked_attention_is_faster("cpu", torch.bfloat16) == blocked_attention
    assert not hardware.blocked_attention_is_faster("cpu", torch.float32)
    model = tiny_model().to_fastest_layout(torch.bfloat16)
    weight = next(m.weight for m in model.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3))
    assert weight.is_contiguous(memory_format=torch.channels_last) == channels_last
    model.to_fastest_layout(torch.float32)
    assert weight.is_contiguous(memory_format=torch.channels_last) == float32_channels_last


def test_unknown_dtypes_are_refused():
    with pytest.raises(ValueError, match="dtype must be one of auto, float32, bfloat16, float16; got 'int8'"):
        hardware.resolve_dtype("int8", "cpu")
    with pytest.raises(ValueError, match="torch.float32, torch.bfloat16 or torch.float16"):
        hardware.resolve_dtype(torch.int8, "cpu")


def test_emulated_bfloat16_warns_once_with_the_measured_factor(cpu_bfloat16, monkeypatch):
    monkeypatch.setattr(hardware, "_warn_emulated_bfloat16", hardware._warn_emulated_bfloat16.__wrapped__)
    cpu_bfloat16(True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hardware.warn_if_emulated(torch.bfloat16, "cpu")  # native: silent
        hardware.warn_if_emulated(torch.float32, "cpu")
    cpu_bfloat16(False)
    with pytest.warns(UserWarning, match=rf"about {hardware.EMULATED_BFLOAT16_SLOWDOWN:g}x slower than float32"):
        hardware.warn_if_emulated(torch.bfloat16, "cpu")


def test_the_capability_checks_agree_with_this_machine():
    """What PyTorch reports, read once per process; the fast routes are tested where they exist."""
    assert hardware.onednn_bfloat16() == (
        torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    )
    assert hardware.onednn_bfloat16.cache_info().currsize == 1
    if hardware.native_bfloat16("cpu"):
        assert hardware.onednn_bfloat16()


@pytest.mark.parametrize("autocast", [False, True])
def test_float32_convolutions_round_float32_sums_to_bfloat16(autocast):
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(8, 4, 3, padding=1)
    image = torch.randn(1, 8, 12, 16)
    expected = torch.nn.functional.conv2d(image.double(), conv.weight.double(), conv.bias.double(), padding=1)
    if not autocast:
        conv, image = conv.to(torch.bfloat16), image.to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast), hardware.Float32Convolutions():
        output = conv(image)
    in_float32 = torch.nn.functional.conv2d(image.float(), conv.weight.float(), conv.bias.float(), padding=1)
    assert output.dtype == torch.bfloat16 and torch.equal(output, in_float32.bfloat16())
    torch.testing.assert_close(output.double(), expected, rtol=0.02, atol=0.05)


@pytest.mark.parametrize("native", [False, True])
def test_bfloat16_fallbacks_only_where_bfloat16_is_not_native(cpu_bfloat16, native):
    cpu_bfloat16(native)
    with hardware.bfloat16_fallbacks("cpu", torch.bfloat16) as mode:
        assert isinstance(mode, hardware.Float32Convolutions) != native
    with torch.autocast("cpu", dtype=torch.bfloat16), hardware.bfloat16_fallbacks("cpu", torch.float32) as mode:
        assert isinstance(mode, hardware.Float32Convolutions) != native
    with hardware.bfloat16_fallbacks("cpu", torch.float32) as mode:  # float32 passes run untouched
        assert mode is None
    with hardware.bfloat16_fallbacks("cuda", torch.bfloat16) as mode:
        assert mode is None
