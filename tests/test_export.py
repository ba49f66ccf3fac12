"""Export to ONNX and `torch.export`: one export of a tiny model runs at two other sizes and matches eager PyTorch; the
check against eager and its noise floor; the model-code pieces that make it exportable compute what they replaced;
`vitas-hf export` end to end.

Tracing is most of this file's time, so it traces twice: the dynamic float32 program (shared by the ONNX and the
torch.export tests) and the CLI's static bfloat16 one."""

from __future__ import annotations

import importlib.util
from functools import partial

import onnx
import pytest
import torch
import torch.nn.functional as F

from tests.helpers import random_pair, tiny_model
from vitas_hf import ViTAStereoModel
from vitas_hf.adapter.cam import shifted_window_mask
from vitas_hf.backbone import bicubic_interpolation_matrix
from vitas_hf.cli import main
from vitas_hf.export import (
    INPUT_NAMES,
    ExportCheck,
    ViTAStereoForExport,
    check_against_eager,
    export_program,
    onnxruntime_session,
    program_to_onnx,
    run_onnx,
    scene_inputs,
)

TOLERANCE_PX = 1e-3
NUM_ITERATIONS = 2
# two sizes other than the traced one (batch 2, 128 x 192): another batch, wider and taller than traced
SIZES = [(1, 128, 256), (3, 256, 128)]


@pytest.fixture(scope="module")
def model():
    """The tiny model with its disparity head scaled down to updates of about a pixel per GRU iteration, as a trained
    model makes. Random weights move tens of pixels per iteration and amplify float32 rounding about tenfold per
    iteration (a 1e-6 relative change of the input moves eager PyTorch itself by 1.5e-3 px after two iterations)."""
    model = tiny_model()
    with torch.no_grad():
        for parameter in model.backend.update_block.disp_head.conv2.parameters():
            parameter.mul_(0.1)
    return model


@pytest.fixture(scope="module")
def program(model):
    return export_program(model, height=128, width=192, num_iterations=NUM_ITERATIONS)


@pytest.fixture(scope="module")
def onnx_path(program, tmp_path_factory):
    return program_to_onnx(program, tmp_path_factory.mktemp("onnx") / "tiny.onnx")


@pytest.fixture(scope="module")
def onnx_session(onnx_path):
    return onnxruntime_session(onnx_path)


def eager(model, left, right):
    with torch.no_grad():
        return ViTAStereoForExport(model, NUM_ITERATIONS)(left, right)


@pytest.fixture(scope="module")
def pairs_and_eager(model):
    """Per size of `SIZES`: a random pair and eager PyTorch's disparity, computed once for both export formats."""
    cases = {}
    for batch_size, height, width in SIZES:
        left, right = random_pair(batch_size, height, width, seed=height + width)
        cases[batch_size, height, width] = left, right, eager(model, left, right)
    return cases


@pytest.mark.parametrize("size", SIZES)
def test_onnxruntime_matches_eager_at_other_sizes(onnx_session, pairs_and_eager, size):
    left, right, expected = pairs_and_eager[size]
    exported = run_onnx(onnx_session, left, right)
    assert exported.shape == size
    torch.testing.assert_close(exported, expected, rtol=0, atol=TOLERANCE_PX)


@pytest.fixture(scope="module")
def reloaded_program(program, tmp_path_factory):
    path = tmp_path_factory.mktemp("program") / "tiny.pt2"
    torch.export.save(program, path)
    return torch.export.load(path).module()


@pytest.mark.parametrize("size", SIZES)
def test_saved_torch_export_program_matches_eager_at_other_sizes(reloaded_program, pairs_and_eager, size):
    left, right, expected = pairs_and_eager[size]
    with torch.no_grad():
        exported = reloaded_program(left, right)
    assert exported.shape == size
    torch.testing.assert_close(exported, expected, rtol=0, atol=TOLERANCE_PX)


def test_onnx_graph_has_named_dynamic_inputs(onnx_path):
    graph = onnx.load(str(onnx_path)).graph
    assert [value.name for value in graph.input] == list(INPUT_NAMES)
    assert [value.name for value in graph.output] == ["predicted_disparity"]
    for value in graph.input:
        dims = value.type.tensor_type.shape.dim
        assert dims[1].dim_value == 3
        assert all(dims[axis].dim_param for axis in (0, 2, 3)), dims  # batch, height, width symbolic


@pytest.mark.parametrize(("height", "width"), [(96, 128), (128, 160), (64, 128)])
def test_exported_program_refuses_unpadded_and_too_small_sizes(reloaded_program, height, width):
    left, right = random_pair(1, height, width)
    with pytest.raises(AssertionError):  # the program's shape guards: multiples of 64, at least 128
        reloaded_program(left, right)


def test_export_refuses_unpadded_trace_sizes(model):
    with pytest.raises(ValueError, match="multiples of 64"):
        export_program(model, height=100, width=128)


def test_check_accepts_the_tolerance_or_a_multiple_of_the_noise_floor():
    assert ExportCheck(difference=9e-4, noise_floor=0.0, tolerance=1e-3).passed
    assert ExportCheck(difference=3e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=2.0).passed
    assert not ExportCheck(difference=5e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=2.0).passed
    assert not ExportCheck(difference=3e-3, noise_floor=2e-3, tolerance=1e-3, noise_multiple=0.0).passed


def test_check_compares_onnxruntime_with_eager_on_a_synthetic_scene(model, onnx_session):
    left, right = scene_inputs(model, 1, 128, 256)
    assert left.shape == right.shape == (1, 3, 128, 256) and left.dtype == torch.float32
    assert -2.2 < left.min() and left.max() < 2.7 and not torch.equal(left, right)  # normalised uint8 views
    check = check_against_eager(partial(run_onnx, onnx_session), model, left, right, NUM_ITERATIONS)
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
    torch.testing.assert_close(exported, eager(bfloat16_model, left, right), rtol=0, atol=TOLERANCE_PX)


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
