"""Export to ONNX and `torch.export`: one export per config layout (a tiny config, and the released model's layout
with narrow widths) runs at its traced size, at a smaller and at a larger size of another aspect ratio and matches
eager PyTorch; the check against eager and its noise floor; the model-code pieces that make it exportable compute
what they replaced; `vitas-hf export` end to end.

Tracing is most of this file's time, so it traces three times: one dynamic float32 program per layout (each shared
by the ONNX and the torch.export tests) and the CLI's static bfloat16 one."""

from __future__ import annotations

import importlib.util
import re
from functools import partial

import onnx
import pytest
import torch
import torch.nn.functional as F
from torch.export import Dim

from tests.helpers import random_pair, tiny_model
from vitas_hf import ViTAStereoModel
from vitas_hf.adapter.cam import CrossAttentionModule, shifted_window_mask
from vitas_hf.backbone import bicubic_interpolation_matrix
from vitas_hf.cli import main
from vitas_hf.export import (
    INPUT_NAMES,
    MIN_DYNAMIC_BLOCKS,
    ExportCheck,
    ViTAStereoForExport,
    check_against_eager,
    check_sizes,
    eager_noise_floor,
    export_program,
    onnxruntime_session,
    program_to_onnx,
    run_onnx,
    scene_inputs,
)

TOLERANCE_PX = 1e-3
NUM_ITERATIONS = 2
# Per layout: config overrides of tests.helpers.tiny_config, the traced size, the (batch, height, width) run at (the
# traced size, smaller ones and a larger one of another aspect ratio; batch 2 is traced) and the formats checked.
LAYOUTS = {
    # 4 blocks of width 32, 2 heads, hooks 1-4, a 4 x 4 position grid; traced at the CLI's default size
    "tiny": ({}, (256, 512), [(2, 256, 512), (1, 128, 256), (1, 192, 320), (3, 384, 1280)], ("onnx", "program")),
    # the released ViT-L/14 layout at width 64: 24 blocks, 16 heads, hooks 5/12/18/24, the 37 x 37 grid of 518 px,
    # the default disparity range; narrow SDM and GRU widths (the released ones cost minutes on a CPU). The program
    # only: translating its 24 blocks to ONNX takes most of the suite's time budget on a 2-core CPU (the ONNX
    # graph is the program's, checked on the tiny layout; the released sizes were checked by `vitas-hf export
    # --check`, docs/deployment.md)
    "released_layout": (
        dict(
            backbone=dict(
                hidden_size=64,
                num_hidden_layers=24,
                num_attention_heads=16,
                intermediate_size=256,
                image_size=518,
                out_indices=[5, 12, 18, 24],
            ),
            pafm_num_heads=8,
            max_disparity=192,
        ),
        (256, 512),
        [(1, 256, 512), (1, 128, 256), (1, 192, 320), (1, 384, 1280)],
        ("program",),
    ),
}
CASES = {
    export_format: [
        (layout, size)
        for layout, (_, _, sizes, formats) in LAYOUTS.items()
        if export_format in formats
        for size in sizes
    ]
    for export_format in ("onnx", "program")
}


def calmed_model(**overrides) -> ViTAStereoModel:
    """A tiny model with its disparity head scaled down to updates of about a pixel per GRU iteration, as a trained
    model makes. Random weights move tens of pixels per iteration and amplify float32 rounding about tenfold per
    iteration (a 1e-6 relative change of the input moves eager PyTorch itself by 1.5e-3 px after two iterations)."""
    model = tiny_model(**overrides)
    with torch.no_grad():
        for parameter in model.backend.update_block.disp_head.conv2.parameters():
            parameter.mul_(0.1)
    return model


@pytest.fixture(scope="module")
def model():
    return calmed_model()


def eager(model, left, right):
    with torch.no_grad():
        return ViTAStereoForExport(model, NUM_ITERATIONS)(left, right)


class LayoutExport:
    """One layout's model, its dynamic program (traced once), that program saved and reloaded, its ONNX session, and
    per size a random pair with eager PyTorch's disparity and noise floor (computed once for both formats)."""

    def __init__(self, layout: str, folder):
        overrides, (height, width), sizes, formats = LAYOUTS[layout]
        self.model = model = calmed_model(**overrides) if overrides else calmed_model()
        self.program = export_program(model, height=height, width=width, num_iterations=NUM_ITERATIONS)
        torch.export.save(self.program, folder / "program.pt2")
        self.reloaded = torch.export.load(folder / "program.pt2").module()
        if "onnx" in formats:
            self.onnx_path = program_to_onnx(self.program, folder / "model.onnx")
            self.session = onnxruntime_session(self.onnx_path)
        self.cases = {}
        for batch_size, size_height, size_width in sizes:
            left, right = random_pair(batch_size, size_height, size_width, seed=size_height + size_width)
            expected = eager(model, left, right)
            floor = eager_noise_floor(ViTAStereoForExport(model, NUM_ITERATIONS), left, right, expected)
            self.cases[batch_size, size_height, size_width] = left, right, expected, floor

    def check(self, run_export, size) -> ExportCheck:
        left, right, expected, floor = self.cases[size]
        with torch.no_grad():
            exported = run_export(left, right)
        assert exported.shape == size
        return ExportCheck((exported - expected).abs().max().item(), floor, TOLERANCE_PX)


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """`exports(layout)`: that layout's [`LayoutExport`], made when first asked for, then shared."""
    made = {}

    def get(layout: str) -> LayoutExport:
        if layout not in made:
            made[layout] = LayoutExport(layout, tmp_path_factory.mktemp(layout))
        return made[layout]

    return get


@pytest.mark.parametrize(("layout", "size"), CASES["onnx"])
def test_onnxruntime_matches_eager_at_the_traced_a_smaller_and_a_larger_size(exports, layout, size):
    export = exports(layout)
    check = export.check(partial(run_onnx, export.session), size)
    print(f"{layout} {size}: |onnx - eager| {check.difference:.3g} px, eager's noise floor {check.noise_floor:.3g} px")
    assert check.passed, check  # 1e-3 px, or twice eager's own noise floor where that is larger


@pytest.mark.parametrize(("layout", "size"), CASES["program"])
def test_saved_torch_export_program_matches_eager_at_the_traced_a_smaller_and_a_larger_size(exports, layout, size):
    export = exports(layout)
    check = export.check(export.reloaded, size)
    print(f"{layout} {size}: |program - eager| {check.difference:.3g} px, noise floor {check.noise_floor:.3g} px")
    assert check.passed, check


def test_the_program_declares_the_sizes_it_serves(exports):
    program = exports("tiny").program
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


def test_onnx_graph_has_named_dynamic_inputs(exports):
    graph = onnx.load(str(exports("tiny").onnx_path)).graph
    assert [value.name for value in graph.input] == list(INPUT_NAMES)
    assert [value.name for value in graph.output] == ["predicted_disparity"]
    for value in graph.input:
        dims = value.type.tensor_type.shape.dim
        assert dims[1].dim_value == 3
        assert all(dims[axis].dim_param for axis in (0, 2, 3)), dims  # batch, height, width symbolic


@pytest.mark.parametrize(("height", "width"), [(96, 128), (128, 160), (64, 128)])
def test_exported_program_refuses_unpadded_and_too_small_sizes(exports, height, width):
    left, right = random_pair(1, height, width)
    with pytest.raises(AssertionError):  # the program's shape guards: multiples of 64, at least 128
        exports("tiny").reloaded(left, right)


def test_export_refuses_unpadded_trace_sizes(model):
    with pytest.raises(ValueError, match="multiples of 64"):
        export_program(model, height=100, width=128)


def test_check_accepts_the_tolerance_or_a_multiple_of_the_noise_floor():
    assert ExportCheck(difference=9e-4, noise_floor=0.0, tolerance=1e-3).passed
    assert ExportCheck(difference=3e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=2.0).passed
    assert not ExportCheck(difference=5e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=2.0).passed
    assert not ExportCheck(difference=3e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=0.0).passed


def test_check_compares_onnxruntime_with_eager_on_a_synthetic_scene(exports):
    export = exports("tiny")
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


@pytest.fixture(scope="module")
def saved_model(model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("model")
    model.save_pretrained(folder)
    return folder


def test_cli_exports_a_checked_static_bfloat16_torch_export_program(saved_model, tmp_path, capsys):
    output = tmp_path / "tiny.pt2"
    argv = ["export", "--model", str(saved_model), "--format", "torch-export", "--output", str(output)]
    argv += ["--height", "64", "--width", "128", "--num-iterations", str(NUM_ITERATIONS), "--static-shapes"]
    assert main([*argv, "--dtype", "bf16", "--check"]) == 0
    printed = capsys.readouterr().out
    assert "max |export - eager|" in printed and "noise floor" in printed and printed.rstrip().endswith("PASSED")
    bfloat16_model = ViTAStereoModel.from_pretrained(saved_model, dtype=torch.bfloat16).eval()
    left, right = (view.to(torch.bfloat16) for view in random_pair(1, 64, 128))
    with torch.no_grad():
        exported = torch.export.load(output).module()(left, right)
    assert exported.dtype == torch.float32  # disparities stay float32 under bfloat16 weights
    # bfloat16 rounding: within 1e-3 px or twice eager's own noise floor, as --check judges (on a CPU without oneDNN
    # bfloat16, eager's convolutions run the float32 fallback and the graph PyTorch's bfloat16 kernels)
    expected = eager(bfloat16_model, left, right)
    floor = eager_noise_floor(ViTAStereoForExport(bfloat16_model, NUM_ITERATIONS), left, right, expected)
    check = ExportCheck((exported - expected).abs().max().item(), floor, TOLERANCE_PX)
    assert check.passed, check


def test_cli_refuses_to_overwrite(saved_model, tmp_path, capsys):
    output = tmp_path / "tiny.onnx"
    output.write_bytes(b"keep")
    argv = ["export", "--model", str(saved_model), "--format", "onnx", "--output", str(output)]
    assert main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert output.read_bytes() == b"keep"


def test_cli_reports_an_unloadable_model(tmp_path, capsys):
    argv = ["export", "--model", str(tmp_path / "missing"), "--format", "onnx", "--output", str(tmp_path / "x.onnx")]
    assert main(argv) == 2
    assert "cannot load a model" in capsys.readouterr().err


def test_cli_names_the_export_extra_when_onnxscript_is_missing(saved_model, tmp_path, capsys, monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None if name == "onnxscript" else find_spec(name))
    output = tmp_path / "tiny.onnx"
    assert main(["export", "--model", str(saved_model), "--format", "onnx", "--output", str(output)]) == 2
    assert "onnxscript: pip install 'vitas-hf[export]'" in capsys.readouterr().err
    assert not output.exists()


def test_cli_refuses_to_check_bfloat16_onnx_on_the_cpu_provider(saved_model, tmp_path, capsys):
    output = tmp_path / "tiny.onnx"
    argv = ["export", "--model", str(saved_model), "--format", "onnx", "--output", str(output), "--dtype", "bf16"]
    assert main([*argv, "--check"]) == 2
    assert "no bfloat16 Conv" in capsys.readouterr().err
    assert not output.exists()
