"""`vitas-hf`'s one error path: every refusal is one line `vitas-hf <command>: error: ...` and exit code 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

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


@pytest.mark.slow  # runs python -m vitas_hf.cli in a subprocess
def test_python_dash_m_gives_the_same_one_line(tmp_path):
    """As `python -m vitas_hf.cli`, the commands' UsageError is the one `main` catches (not a `__main__` copy)."""
    source = Path(__file__).resolve().parents[1] / "src"
    command = [sys.executable, "-m", "vitas_hf.cli", "export", "--model", "m", "--format", "onnx", "--output", "x"]
    run = subprocess.run(
        [*command, "--batch-size", "0"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(source)},
    )
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    assert run.stderr.splitlines()[-1] == "vitas-hf export: error: --batch-size must be positive, got 0"
