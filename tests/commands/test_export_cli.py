"""`vitas-hf export` end to end on a saved tiny model: a checked static bfloat16 program, and the refusals that write
nothing."""

from __future__ import annotations

import importlib.util
import shutil

import pytest
import torch

from tests.helpers.export import NUM_ITERATIONS, calmed_model
from vitas_hf.cli import main


@pytest.fixture(scope="module")
def model():
    """The calmed tiny model, which conftest's `model_dir` saves for the CLI."""
    return calmed_model()


@pytest.mark.slow  # traces and checks a program
def test_cli_exports_a_checked_static_bfloat16_torch_export_program(model_dir, tmp_path, capsys):
    output = tmp_path / "tiny.pt2"
    argv = ["export", "--model", str(model_dir), "--format", "torch-export", "--output", str(output)]
    argv += ["--height", "64", "--width", "128", "--num-iterations", str(NUM_ITERATIONS), "--static-shapes"]
    assert main([*argv, "--dtype", "bf16", "--check"]) == 0
    printed = capsys.readouterr().out
    # --check ran the program against eager (within 1e-3 px or twice eager's noise floor: on a CPU without native
    # bfloat16, eager's convolutions run the float32 fallback and the graph bfloat16 kernels, PyTorch's or oneDNN's
    # converted ones)
    assert "max |export - eager|" in printed and "noise floor" in printed and printed.rstrip().endswith("PASSED")
    program = torch.export.load(output)
    views = [node.meta["val"] for node in program.graph.nodes if node.name in program.graph_signature.user_inputs]
    (output_node,) = (node.args[0][0] for node in program.graph.nodes if node.op == "output")
    disparity = output_node.meta["val"]
    assert [(tuple(view.shape), view.dtype) for view in views] == [((1, 3, 64, 128), torch.bfloat16)] * 2  # static
    assert disparity.dtype == torch.float32 and disparity.shape == (1, 64, 128)  # float32 under bfloat16 weights


def test_cli_refuses_to_overwrite(model_dir, tmp_path, capsys):
    output = tmp_path / "tiny.onnx"
    output.write_bytes(b"keep")
    argv = ["export", "--model", str(model_dir), "--format", "onnx", "--output", str(output)]
    assert main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert output.read_bytes() == b"keep"


def test_cli_reports_an_unloadable_model(tmp_path, capsys):
    argv = ["export", "--model", str(tmp_path / "missing"), "--format", "onnx", "--output", str(tmp_path / "x.onnx")]
    assert main(argv) == 2
    assert "missing: no such local folder" in capsys.readouterr().err
    (tmp_path / "missing").mkdir()  # a folder without a model
    assert main(argv) == 2
    assert "missing is not a model folder (no config.json)" in capsys.readouterr().err
    (tmp_path / "missing" / "config.json").write_text("{}")  # a config, no weights
    assert main(argv) == 2
    assert "cannot load a model" in capsys.readouterr().err


def test_cli_names_a_mistyped_local_model_folder_at_once(model_dir, tmp_path, capsys, monkeypatch):
    """'models/name' is also shaped like a Hub id; next to a local models/ it is a mistyped path, refused before the
    Hub client's retries (tens of seconds offline)."""
    (tmp_path / "models").mkdir()
    shutil.copytree(model_dir, tmp_path / "models" / "tiny")
    monkeypatch.chdir(tmp_path)
    assert main(["export", "--model", "models/tin", "--format", "onnx", "--output", "x.onnx"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--model models/tin: no such local folder (model folders in models/: tiny)" in err


def test_cli_names_the_export_extra_when_onnxscript_is_missing(model_dir, tmp_path, capsys, monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None if name == "onnxscript" else find_spec(name))
    output = tmp_path / "tiny.onnx"
    assert main(["export", "--model", str(model_dir), "--format", "onnx", "--output", str(output)]) == 2
    assert "onnxscript: pip install 'vitas-hf[export]'" in capsys.readouterr().err
    assert not output.exists()


def test_cli_refuses_to_check_bfloat16_onnx_on_the_cpu_provider(model_dir, tmp_path, capsys):
    output = tmp_path / "tiny.onnx"
    argv = ["export", "--model", str(model_dir), "--format", "onnx", "--output", str(output), "--dtype", "bf16"]
    assert main([*argv, "--check"]) == 2
    assert "no bfloat16 Conv" in capsys.readouterr().err
    assert not output.exists()


def test_cli_refuses_auto_iterations_saying_why(model_dir, tmp_path, capsys):
    output = tmp_path / "tiny.pt2"
    argv = ["export", "--model", str(model_dir), "--format", "torch-export", "--output", str(output)]
    assert main([*argv, "--num-iterations", "auto"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "runs a fixed number of refinement iterations" in err and "pass a number" in err
    assert not output.exists()


def test_the_help_says_that_auto_iterations_are_refused(capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    help = " ".join(capsys.readouterr().out.split())  # argparse wraps the text
    assert "auto is refused" in help and "--tolerance)" not in help  # not predict's help


@pytest.mark.slow  # traces the float32 graph, calibrates and checks the int8 one
def test_cli_writes_a_checked_static_int8_onnx_graph(model_dir, tmp_path, capsys):
    import onnx

    output = tmp_path / "tiny_int8.onnx"
    argv = ["export", "--model", str(model_dir), "--format", "onnx", "--output", str(output), "--quantize", "int8"]
    argv += ["--height", "64", "--width", "128", "--num-iterations", str(NUM_ITERATIONS), "--static-shapes"]
    assert main([*argv, "--calibration-pairs", "1", "--check"]) == 0
    printed = capsys.readouterr().out
    assert "onnx, int8 (" in printed and "mean |int8 - eager float32| = " in printed
    assert printed.rstrip().endswith("check at 1 size(s): PASSED")
    graph = onnx.load(str(output)).graph
    operators = {node.op_type for node in graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv", "MatMul"} <= operators
    assert sorted(path.name for path in tmp_path.iterdir()) == ["tiny_int8.onnx"]  # no work files left


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (
            ["--format", "torch-export", "--quantize", "int8"],
            "--quantize int8 writes an ONNX graph: pass --format onnx",
        ),
        (["--format", "onnx", "--quantize", "int8", "--dtype", "bf16"], "quantizes the float32 graph"),
        (["--format", "onnx", "--quantize", "int8", "--max-mean-change", "0"], "--max-mean-change must be a positive"),
        (["--format", "onnx", "--opset", "5"], "--opset 5: torch.onnx translates to opset 18 or later"),
        (["--format", "onnx", "--check", "--tolerance", "-1"], "argument --tolerance: must be non-negative, got -1"),
        (
            ["--format", "onnx", "--noise-multiple", "-0.5"],
            "argument --noise-multiple: must be non-negative, got -0.5",
        ),
    ],
)
def test_cli_refuses_an_int8_export_it_cannot_make_in_one_line(model_dir, tmp_path, capsys, flags, message):
    output = tmp_path / "tiny.onnx"
    assert main(["export", "--model", str(model_dir), "--output", str(output), *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not output.exists()
