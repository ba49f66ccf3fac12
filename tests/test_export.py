"""Export to ONNX and `torch.export` of the tiny config: one dynamic program, traced at the CLI's default size, runs
at that size, at smaller ones and at a larger one of another aspect ratio, in ONNX Runtime and reloaded, and matches
eager PyTorch; the check against eager and its noise floor; the model-code pieces that make it exportable compute
what they replaced. The released layout is `tests/test_export_released_layout.py`, `vitas-hf export` is
`tests/test_export_cli.py` (files of their own, so that parallel test workers trace them side by side).

Tracing is most of this file's time, so it traces once: the module's program is shared by the ONNX and the
torch.export tests."""

from __future__ import annotations

import re
from functools import partial

import onnx
import pytest
import torch
import torch.nn.functional as F
from torch.export import Dim

from tests.helpers import random_pair
from tests.helpers.export import NUM_ITERATIONS, TOLERANCE_PX, LayoutExport, calmed_model, eager
from vitas_hf.adapter.cam import CrossAttentionModule, shifted_window_mask
from vitas_hf.backbone import bicubic_interpolation_matrix
from vitas_hf.export import (
    INPUT_NAMES,
    MIN_DYNAMIC_BLOCKS,
    ExportCheck,
    NonFiniteReferenceError,
    check_against_eager,
    check_sizes,
    export_program,
    onnxruntime_session,
    run_onnx,
    scene_inputs,
)

pytestmark = pytest.mark.slow  # the module fixture exports the tiny model: torch.export, ONNX, an ONNX Runtime session

# 4 blocks of width 32, 2 heads, hooks 1-4, a 4 x 4 position grid; traced at the CLI's default size (batch 2) and run
# there, at smaller sizes (batch 1 and 3) and at a larger one of another aspect ratio
TRACED = (256, 512)
SIZES = [(2, 256, 512), (1, 128, 256), (3, 192, 320), (1, 384, 1280)]


@pytest.fixture(scope="module")
def model():
    return calmed_model()


@pytest.fixture(scope="module")
def export(tmp_path_factory) -> LayoutExport:
    return LayoutExport({}, TRACED, SIZES, folder=tmp_path_factory.mktemp("tiny"))


@pytest.mark.parametrize("size", SIZES)
def test_onnxruntime_matches_eager_at_the_traced_a_smaller_and_a_larger_size(export, size):
    check = export.check(partial(run_onnx, export.session), size)
    print(f"{size}: |onnx - eager| {check.difference:.3g} px, eager's noise floor {check.noise_floor:.3g} px")
    assert check.passed, check  # 1e-3 px, or twice eager's own noise floor where that is larger


@pytest.mark.parametrize("size", SIZES)
def test_saved_torch_export_program_matches_eager_at_the_traced_a_smaller_and_a_larger_size(export, size):
    check = export.check(export.reloaded, size)
    print(f"{size}: |program - eager| {check.difference:.3g} px, noise floor {check.noise_floor:.3g} px")
    assert check.passed, check


def test_the_program_declares_the_sizes_it_serves(export):
    program = export.program
    left = next(node for node in program.graph.nodes if node.op == "placeholder" and node.name == INPUT_NAMES[0])
    for size in left.meta["val"].shape[2:]:  # 64 * blocks
        (blocks,) = size.node.expr.free_symbols
        assert program.range_constraints[blocks].lower == MIN_DYNAMIC_BLOCKS


def test_a_trace_after_eager_calls_at_other_sizes_is_the_same_graph():
    """The sine position tables are cached per size in eager mode; a trace computes them in the graph, so eager calls
    at other sizes (which fill the cache) change nothing in a later export of the CAM, which stays exact elsewhere."""
    torch.manual_seed(0)
    cam = CrossAttentionModule(channels=32, num_splits=2, num_layers=2, ffn_expansion=2).eval()
    dynamic_shapes = ({2: 8 * Dim("height_blocks", min=2), 3: 8 * Dim("width_blocks", min=2)},)

    def export():
        return torch.export.export(cam, (torch.randn(4, 32, 16, 24),), dynamic_shapes=dynamic_shapes, strict=False)

    def code(program):
        return re.sub(r'File ".*?", line \d+', "", program.graph_module.code)

    cold = export()
    with torch.no_grad():
        for height, width in [(16, 24), (8, 16), (32, 8)]:
            cam(torch.randn(2, 32, height, width))
    warm = export()
    assert code(warm) == code(cold) and not warm.constants
    features = torch.randn(4, 32, 32, 48)
    with torch.no_grad():
        torch.testing.assert_close(warm.module()(features), cam(features), rtol=0, atol=0)


def test_check_sizes_are_the_traced_a_smaller_and_a_larger_one_of_another_aspect_ratio():
    assert check_sizes(256, 512, 64) == [(256, 512), (128, 256), (384, 1280)]
    assert check_sizes(128, 192, 64) == [(128, 192), (128, 128), (192, 448)]
    assert check_sizes(128, 128, 64) == [(128, 128), (192, 320)]  # traced at the smallest size served
    assert check_sizes(64, 128, 64, static_shapes=True) == [(64, 128)]


def test_export_refuses_to_trace_a_dynamic_graph_below_the_sizes_it_serves(model):
    with pytest.raises(ValueError, match="multiples of 64 from 128"):
        export_program(model, height=64, width=128)


def test_onnx_graph_has_named_dynamic_inputs(export):
    graph = onnx.load(str(export.onnx_path)).graph
    assert [value.name for value in graph.input] == list(INPUT_NAMES)
    assert [value.name for value in graph.output] == ["predicted_disparity"]
    for value in graph.input:
        dims = value.type.tensor_type.shape.dim
        assert dims[1].dim_value == 3
        assert all(dims[axis].dim_param for axis in (0, 2, 3)), dims  # batch, height, width symbolic


@pytest.mark.parametrize(("height", "width"), [(96, 128), (128, 160), (64, 128)])
def test_exported_program_refuses_unpadded_and_too_small_sizes(export, height, width):
    left, right = random_pair(1, height, width)
    with pytest.raises(AssertionError):  # the program's shape guards: multiples of 64, at least 128
        export.reloaded(left, right)


def test_export_refuses_unpadded_trace_sizes(model):
    with pytest.raises(ValueError, match="multiples of 64"):
        export_program(model, height=100, width=128)


def test_check_accepts_the_tolerance_or_a_multiple_of_the_noise_floor():
    assert ExportCheck(difference=9e-4, noise_floor=0.0, tolerance=1e-3).passed
    assert ExportCheck(difference=3e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=2.0).passed
    assert not ExportCheck(difference=5e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=2.0).passed
    assert not ExportCheck(difference=3e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=0.0).passed


def test_check_compares_onnxruntime_with_eager_on_a_synthetic_scene(export):
    left, right = scene_inputs(export.model, 1, 128, 256)
    assert left.shape == right.shape == (1, 3, 128, 256) and left.dtype == torch.float32
    assert -2.2 < left.min() and left.max() < 2.7 and not torch.equal(left, right)  # normalised uint8 views
    session = export.session
    check = check_against_eager(partial(run_onnx, session), export.model, left, right, NUM_ITERATIONS)
    assert check.passed and check.difference <= TOLERANCE_PX
    assert 0 < check.noise_floor < TOLERANCE_PX  # the left view scaled by 1 + 1e-6 moves eager, a little


def test_check_fails_a_wrong_export(model):
    left, right = scene_inputs(model, 1, 64, 128, seed=3)
    check = check_against_eager(lambda *views: eager(model, *views) + 0.1, model, left, right, NUM_ITERATIONS)
    assert not check.passed and check.difference == pytest.approx(0.1, abs=1e-4)


def test_check_refuses_a_reference_that_is_not_finite():
    """A model that overflows its dtype (the shipped model's context features in float16) leaves eager with NaN:
    the check says so instead of reporting a NaN difference as the export's failure."""
    model = calmed_model()
    with torch.no_grad():
        model.backend.update_block.disp_head.conv2.bias.fill_(float("inf"))
    left, right = scene_inputs(model, 1, 64, 128)
    with pytest.raises(NonFiniteReferenceError, match="eager PyTorch's float32 disparity is not finite at 100% of"):
        check_against_eager(lambda *views: torch.zeros(1, 64, 128), model, left, right, NUM_ITERATIONS)


@pytest.mark.parametrize(("rows", "grid"), [(8, 4), (4, 4), (24, 37), (37, 37), (80, 37)])
def test_bicubic_interpolation_matrix_is_torch_bicubic_with_a_scale_factor(rows, grid):
    values = torch.randn(1, 1, grid, 3, generator=torch.Generator().manual_seed(rows))
    scale = (rows + 0.1) / grid
    expected = F.interpolate(values, scale_factor=(scale, 1.0), mode="bicubic", antialias=False)[0, 0]
    resized = bicubic_interpolation_matrix(rows, grid, scale) @ values[0, 0]
    torch.testing.assert_close(resized, expected, rtol=0, atol=1e-5)


def test_shifted_window_mask_separates_the_swin_regions():
    # an 8 x 4 map in 2 x 2 windows of 4 x 2, shifted by (2, 1): regions along rows 0 0 0 0 1 1 2 2, columns 0 0 1 2
    region = torch.tensor([0, 0, 0, 0, 1, 1, 2, 2])[:, None] * 3 + torch.tensor([0, 0, 1, 2])[None, :]
    windows = region.view(2, 4, 2, 2).permute(0, 2, 1, 3).reshape(4, 8)
    expected = (windows[:, :, None] != windows[:, None, :]).float() * -100.0
    torch.testing.assert_close(shifted_window_mask(8, 4, 2, 2, torch.device("cpu")), expected)


def test_int8_quantization_keeps_the_sensitive_modules_float32_and_serves_every_size(export, tmp_path):
    """The selection leaves the Conv / MatMul nodes of `KEEP_FLOAT_MODULES` and the products of two activations
    unquantized and quantizes the rest, and the int8 graph of the dynamic program, calibrated at the traced size, stays within the
    check's bound of eager float32 there and at a smaller size."""
    from vitas_hf.quantization import (
        KEEP_FLOAT_MODULES,
        MAX_MEAN_CHANGE,
        QUANTIZED_OPS,
        calibration_feeds,
        check_quantized,
        module_paths,
        nodes_to_quantize,
        quantize_onnx_int8,
    )

    model, float_graph = export.model, export.onnx_path
    graph, paths = onnx.load(str(float_graph)).graph, module_paths(float_graph)
    weights = {tensor.name for tensor in graph.initializer}
    weights |= {output for node in graph.node if node.op_type == "Constant" for output in node.output}
    candidates = [node for node in graph.node if node.op_type in QUANTIZED_OPS]
    kept = {node.name for node in candidates if any(re.search(p, paths[node.name]) for p in KEEP_FLOAT_MODULES)}
    products = {node.name for node in candidates if node.op_type == "MatMul" and node.input[1] not in weights}
    chosen = nodes_to_quantize(graph, paths)
    assert kept and products and chosen  # the correlation and the attention products are among the latter
    assert set(chosen) == {node.name for node in candidates} - kept - products
    feeds = calibration_feeds(model, 1, 1, *TRACED)
    assert quantize_onnx_int8(float_graph, tmp_path / "default.onnx", feeds) == len(chosen)
    run_int8 = partial(run_onnx, onnxruntime_session(tmp_path / "default.onnx"))
    checks = check_quantized(run_int8, model, [TRACED, (128, 256)], num_iterations=NUM_ITERATIONS)
    assert all(check.passed and 0 < check.mean_change < MAX_MEAN_CHANGE for _, check in checks), checks
