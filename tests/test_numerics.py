"""
The numerical pieces against plain reference implementations written here loop by loop: shifted window attention,
`linear_sample` against `grid_sample`, the group-wise correlation volume against a loop over disparities, context
upsampling against a loop over neighbours, and the weights of the sequence loss. In float64, so that only a wrong
formula (not rounding) can fail them; the oneDNN route of the 3D convolution, which has no float64, against float64
`F.conv3d` at float32 and bfloat16 tolerances.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from vitas_hf.adapter.cam import window_attention
from vitas_hf.backends.igev.blocks import Conv3d
from vitas_hf.backends.igev.cost_volume import context_upsample, groupwise_correlation_volume
from vitas_hf.backends.sampling import linear_sample
from vitas_hf.losses import sequence_loss


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def reference_window_attention(query, key, value, rows: int, cols: int, shift: bool) -> torch.Tensor:
    """Swin / GMStereo: roll by minus half a window, attend inside each window with the region mask, roll back."""
    batch, height, width, channels = query.shape
    window_height, window_width = height // rows, width // cols
    shift_h, shift_w = (window_height // 2, window_width // 2) if shift else (0, 0)
    query, key, value = (torch.roll(t, (-shift_h, -shift_w), (1, 2)) for t in (query, key, value))
    label = torch.zeros(height, width)
    if shift:  # the nine regions of the shifted map, as Swin's attention mask numbers them
        row_parts = (
            slice(0, height - window_height),
            slice(height - window_height, height - shift_h),
            slice(height - shift_h, height),
        )
        col_parts = (
            slice(0, width - window_width),
            slice(width - window_width, width - shift_w),
            slice(width - shift_w, width),
        )
        for index, (row_part, col_part) in enumerate((r, c) for r in row_parts for c in col_parts):
            label[row_part, col_part] = index
    out = torch.empty_like(query)
    for row in range(rows):
        for col in range(cols):
            ys = slice(row * window_height, (row + 1) * window_height)
            xs = slice(col * window_width, (col + 1) * window_width)
            q, k, v = (t[:, ys, xs].reshape(batch, -1, channels) for t in (query, key, value))
            region = label[ys, xs].reshape(-1)
            scores = q @ k.transpose(1, 2) / channels**0.5 + (region[:, None] != region[None, :]) * -100.0
            out[:, ys, xs] = (scores.softmax(-1) @ v).reshape(batch, window_height, window_width, channels)
    return torch.roll(out, (shift_h, shift_w), (1, 2))


@pytest.mark.parametrize(
    "height, width, rows, cols, shift",
    [
        (8, 12, 2, 2, False),
        (8, 12, 2, 2, True),  # 2D self-attention windows, shifted
        (6, 8, 2, 4, True),  # odd window height (3): shift 1
        (8, 12, 8, 2, True),  # the CAM's 1D cross-attention: one image row per window row, shifted along rows only
        (4, 8, 1, 1, True),  # a single window: a shift by half of it still masks the wrapped part
        (6, 10, 2, 2, True),  # odd window height and width (3 x 5)
        (16, 24, 4, 4, False),
        (16, 24, 4, 4, True),  # 4 x 4 windows
        (12, 20, 12, 2, True),  # one row per window, two windows along each row
        (4, 6, 2, 2, True),  # the smallest 2 x 3 windows
    ],
)
def test_window_attention_matches_a_loop_over_windows(height, width, rows, cols, shift):
    query, key, value = torch.randn(3, 2, height, width, 5, generator=generator(), dtype=torch.float64)
    expected = reference_window_attention(query, key, value, rows, cols, shift)
    torch.testing.assert_close(
        window_attention(query, key, value, rows, cols, shift), expected, rtol=1e-10, atol=1e-10
    )


def test_shifted_windows_differ_from_unshifted_ones():
    query, key, value = torch.randn(3, 1, 8, 8, 4, generator=generator(1), dtype=torch.float64)
    assert not torch.allclose(
        window_attention(query, key, value, 2, 2, True), window_attention(query, key, value, 2, 2, False)
    )


def test_linear_sample_is_grid_sample_in_one_dimension():
    values = torch.randn(3, 4, 9, generator=generator(), dtype=torch.float64)
    positions = torch.rand(3, 50, generator=generator(1), dtype=torch.float64) * 12 - 2  # also outside [0, 8]
    positions[:, :3] = torch.tensor([0.0, 8.0, 3.0], dtype=torch.float64)  # the ends and a whole index
    grid_x = 2 * positions / (values.shape[-1] - 1) - 1
    grid = torch.stack((grid_x, torch.zeros_like(grid_x)), dim=-1)[:, None]  # (N, 1, K, 2)
    expected = F.grid_sample(values[:, :, None], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    torch.testing.assert_close(linear_sample(values, positions), expected[:, :, 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("max_disparity, groups", [(6, 4), (12, 2)])  # 12 > width: the far disparities are all zero
def test_groupwise_correlation_matches_a_loop_over_disparities(max_disparity, groups):
    left, right = torch.randn(2, 2, 8, 5, 10, generator=generator(), dtype=torch.float64)
    batch, channels, height, width = left.shape
    expected = left.new_zeros(batch, groups, max_disparity, height, width)
    for d in range(min(max_disparity, width)):  # IGEV-Stereo's build_gwc_volume
        product = left[..., d:] * right[..., : width - d]
        expected[:, :, d, :, d:] = product.view(batch, groups, channels // groups, height, width - d).mean(2)
    volume = groupwise_correlation_volume(left, right, max_disparity, groups)
    torch.testing.assert_close(volume, expected, rtol=1e-12, atol=1e-12)


def test_context_upsample_is_a_weighted_mean_of_the_3x3_neighbours():
    disparity = torch.randn(2, 1, 3, 5, generator=generator(), dtype=torch.float64)
    weights = torch.randn(2, 9, 12, 20, generator=generator(1), dtype=torch.float64).softmax(1)
    padded = F.pad(disparity[:, 0], (1, 1, 1, 1))
    expected = torch.zeros(2, 12, 20, dtype=torch.float64)
    for y in range(12):
        for x in range(20):
            for k in range(9):  # neighbour k is at (dy, dx) = (k // 3 - 1, k % 3 - 1) of the low-resolution pixel
                neighbour = padded[:, y // 4 + k // 3, x // 4 + k % 3]
                expected[:, y, x] += weights[:, k, y, x] * neighbour
    torch.testing.assert_close(context_upsample(disparity, weights), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("num_predictions", [1, 2, 4, 22])
def test_sequence_loss_weights(num_predictions):
    """Smooth-L1 of the initial disparity plus the L1 of iteration i weighted by (gamma ** (15 / (n - 1))) ** (n - i - 1):
    the last iteration weighs 1, the first gamma ** 15 whatever n."""
    target = torch.full((1, 4, 6), 10.0, dtype=torch.float64)
    initial = target + 0.5  # smooth-L1 of 0.5: 0.125
    errors = [1.0 + i for i in range(num_predictions)]
    predictions = [target + error for error in errors]
    gamma = 0.9
    weights = (
        [1.0]
        if num_predictions == 1
        else [gamma ** (15 * (num_predictions - i - 1) / (num_predictions - 1)) for i in range(num_predictions)]
    )
    if num_predictions > 1:
        assert weights[0] == pytest.approx(gamma**15) and weights[-1] == 1.0
    expected = 0.125 + sum(weight * error for weight, error in zip(weights, errors, strict=True))
    loss = sequence_loss(initial, predictions, target, max_disparity=192, gamma=gamma)
    assert loss.item() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("stride", [1, 2])
def test_conv3d_runs_small_cpu_volumes_on_onednn_with_the_same_sums(stride, native_bfloat16):
    torch.manual_seed(0)
    conv = Conv3d(16, 8, 3, stride=stride, padding=1, bias=False)
    volume = torch.randn(1, 16, 6, 8, 16)  # B * C * D * H = 768: PyTorch's own rule picks its slow native kernel
    expected = F.conv3d(volume.double(), conv.weight.double(), stride=stride, padding=1)
    with torch.profiler.profile() as profile, torch.no_grad():
        output = conv(volume)
    assert "aten::mkldnn_convolution" in {event.key for event in profile.key_averages()}
    torch.testing.assert_close(output.double(), expected, rtol=1e-5, atol=1e-5)
    # bfloat16: oneDNN's bfloat16 kernel where bfloat16 is native, else float32 oneDNN rounded to bfloat16 (never the
    # emulated bfloat16 kernel, which raises on oneDNN and is 90x slower in PyTorch's own)
    with torch.profiler.profile() as profile, torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        output = conv(volume)
    kernels = [event for event in profile.events() if event.name == "aten::mkldnn_convolution"]
    assert len(kernels) == 1 and "slow_conv3d" not in {event.key for event in profile.key_averages()}
    assert output.dtype == torch.bfloat16
    torch.testing.assert_close(output.double(), expected, rtol=0.05, atol=0.1)
    with torch.profiler.profile() as profile:  # training keeps PyTorch's own choice of kernel and its gradients
        conv(volume).sum().backward()
    assert "aten::mkldnn_convolution" not in {event.key for event in profile.key_averages()}


@pytest.mark.parametrize("onednn", [False, True], ids=["no-onednn-bf16", "onednn-bf16-by-conversion"])
def test_conv3d_trains_in_bfloat16_where_bfloat16_is_not_native(monkeypatch, onednn):
    """The fallback computes in float32 with PyTorch's kernel and gradients, rounded to bfloat16: where oneDNN has no
    bfloat16, and where it has it only by conversion (AVX-512 without BF16 instructions)."""
    monkeypatch.setattr("vitas_hf.hardware.onednn_bfloat16", lambda: onednn)
    monkeypatch.setattr("vitas_hf.hardware.cpu_native_bfloat16", lambda: False)
    torch.manual_seed(0)
    conv = Conv3d(4, 4, 3, padding=1)
    volume = torch.randn(2, 4, 4, 6, 8, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        output = conv(volume)
    assert output.dtype == torch.bfloat16
    in_float32 = F.conv3d(volume.detach(), conv.weight.detach(), conv.bias.detach(), padding=1)
    assert torch.equal(output, in_float32.bfloat16())
    output.float().square().sum().backward()
    expected = F.conv3d(volume.double(), conv.weight.double(), conv.bias.double(), padding=1)
    torch.testing.assert_close(output.double(), expected, rtol=0.02, atol=0.05)
    assert conv.weight.grad is not None and torch.isfinite(conv.weight.grad).all()
