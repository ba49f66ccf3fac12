"""`vitas-hf`'s one error path: every refusal is one line `vitas-hf <command>: error: ...` and exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import PIL.Image
import pytest
import torch

from vitas_hf.cli import UsageError, main


@pytest.mark.parametrize(
    ("argv", "prefix", "message"),
    [
        (["nonsense"], "vitas-hf: error: ", "invalid choice: 'nonsense'"),
        (
            ["predict", "--left", "a.png"],
            "vitas-hf predict: error: ",
            "the following arguments are required: --output",
        ),
        (["predict", "--output", "o", "--batch-size", "two"], "vitas-hf predict: error: ", "invalid int value: 'two'"),
        (
            ["predict", "--output", "o", "--max-size", "9", "--resize-scale", "2"],
            "vitas-hf predict: error: ",
            "not allowed with",
        ),
        (["predict", "--output", "o"], "vitas-hf predict: error: ", "Give --left and --right, or --input"),
        (
            ["export", "--model", "m", "--format", "tflite", "--output", "x"],
            "vitas-hf export: error: ",
            "invalid choice",
        ),
        (["convert", "--output", "o"], "vitas-hf convert: error: ", "required: --checkpoint"),
        (
            ["rectify", "--calibration", "no.json", "--left", "a", "--right", "b", "--output", "o"],
            "vitas-hf rectify: error: ",
            "no.json: no such calibration file",
        ),
        (["convert", "--checkpoint", "no/such.ckpt", "--output", "o"], "vitas-hf convert: error: ", "does not exist"),
    ],
)
def test_a_refusal_is_one_line_and_exit_code_2(argv, prefix, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(prefix) and message in captured.err and captured.err.count("\n") == 1, captured.err
    assert not any(tmp_path.iterdir())  # nothing written


def test_usage_error_is_a_value_error_that_names_its_command():
    error = UsageError("bad", "vitas-hf predict")
    assert isinstance(error, ValueError) and str(error) == "bad" and error.prog == "vitas-hf predict"


@pytest.mark.parametrize("module", ["vitas_hf.cli", "vitas_hf"])
def test_python_dash_m_gives_the_same_one_line(module, tmp_path):
    """As `python -m vitas_hf.cli` and `python -m vitas_hf` (what `accelerate launch -m` runs): the same one line."""
    source = Path(__file__).resolve().parents[2] / "src"
    command = [sys.executable, "-m", module, "export", "--model", "m", "--format", "onnx", "--output", "x"]
    run = subprocess.run(
        [*command, "--batch-size", "0"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(source)},
    )
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    assert run.stderr.splitlines()[-1] == "vitas-hf export: error: argument --batch-size: must be positive, got 0"


def a_bug(*args, **kwargs):
    raise ValueError("a bug inside the command")


@pytest.mark.parametrize(
    ("module", "name", "argv"),
    [
        ("vitas_hf.commands.predict", "prediction_files", ["predict", "--left", "{image}", "--right", "{image}", "--output", "o"]),
        ("vitas_hf.commands.rectify", "StereoRectifier", ["rectify", "--calibration", "{calibration}", "--left", "{image}",
                                                  "--right", "{image}", "--output", "o"]),
        ("vitas_hf.conversion", "load_converted_model", ["convert", "--checkpoint", "{checkpoint}", "--output", "o"]),
    ],
)  # fmt: skip
def test_a_value_error_that_is_no_refusal_keeps_its_traceback(module, name, argv, tmp_path, monkeypatch, capsys):
    """Only the error family is one line and exit 2: a bug's plain ValueError propagates (the console exits 1)."""
    monkeypatch.chdir(tmp_path)
    PIL.Image.new("RGB", (8, 8)).save(tmp_path / "a.png")
    calibration = tmp_path / "calib.json"
    calibration.write_text(json.dumps({"focal_length": 10.0, "cx": 4.0, "cy": 4.0, "baseline": 0.1}))
    torch.save({"x": torch.zeros(1)}, tmp_path / "c.pt")
    monkeypatch.setattr(f"{module}.{name}", a_bug)
    paths = {"image": "a.png", "calibration": str(calibration), "checkpoint": "c.pt"}
    with pytest.raises(ValueError, match="a bug inside the command"):
        main([argument.format(**paths) for argument in argv])
    assert "error:" not in capsys.readouterr().err
