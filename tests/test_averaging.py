"""Weight averaging (`vitas_hf.averaging`, `scripts/average_weights.py`): the weighted sum of every floating-point
tensor, the ends of an interpolation reproduce their models, and checkpoints that cannot be averaged are refused."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from transformers import AutoImageProcessor

from tests.helpers import load_script, tiny_model
from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.averaging import average_weights

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "average_weights.py"


def test_the_average_is_the_weighted_sum_of_every_floating_point_tensor():
    models = [tiny_model(seed) for seed in (0, 1, 2)]
    weights = [0.2, 0.3, 0.5]
    averaged = average_weights(models, weights).state_dict()
    states = [model.state_dict() for model in models]
    for name, tensor in averaged.items():
        if tensor.is_floating_point():
            expected = sum(weight * state[name] for weight, state in zip(weights, states, strict=True))
            torch.testing.assert_close(tensor, expected, msg=name)
        else:
            assert torch.equal(tensor, states[0][name]), name
    assert any(not torch.equal(averaged[name], states[0][name]) for name in averaged)


def test_the_ends_of_an_interpolation_are_their_models():
    first, second = tiny_model(0), tiny_model(1)
    for weights, model in (([1.0, 0.0], first), ([0.0, 1.0], second)):
        averaged = average_weights([first, second], weights).state_dict()
        expected = model.state_dict()
        assert averaged.keys() == expected.keys()
        assert all(
            torch.equal(averaged[name], expected[name]) for name in expected if expected[name].is_floating_point()
        )


def test_the_default_is_the_uniform_average_and_the_inputs_are_untouched():
    first, second = tiny_model(0), tiny_model(1)
    before = {name: tensor.clone() for name, tensor in first.state_dict().items()}
    averaged = average_weights([first, second])
    torch.testing.assert_close(averaged.state_dict(), average_weights([first, second], [0.5, 0.5]).state_dict())
    torch.testing.assert_close(first.state_dict(), before)


@pytest.mark.parametrize(
    "weights, message",
    [([0.5], "1 weights for 2 models"), ([1.5, -0.5], "non-negative"), ([0.5, 0.6], "sum to 1")],
)
def test_bad_weights_are_refused(weights, message):
    with pytest.raises(ValueError, match=message):
        average_weights([tiny_model(0), tiny_model(1)], weights)


def test_models_of_another_architecture_are_refused_with_the_tensor_named():
    with pytest.raises(ValueError, match=r"model 1 has another architecture .* tensor '.*'"):
        average_weights([tiny_model(0), tiny_model(1, sdm_channels=[16, 16, 32, 48])])


def run_script_in_process(monkeypatch, capsys, *arguments) -> tuple[int, str]:
    """`scripts/average_weights.py` with `arguments`, run in this process: its exit code and stderr."""
    script = load_script(SCRIPT)
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), *map(str, arguments)])
    code = script.main()
    return code, capsys.readouterr().err


@pytest.mark.slow  # runs scripts/average_weights.py in a subprocess, as users do (its refusals run in-process)
def test_the_script_writes_a_loadable_average_and_keeps_an_existing_one(tmp_path, monkeypatch, capsys):
    folders = []
    for seed in (0, 1):
        folders.append(tmp_path / f"model{seed}")
        tiny_model(seed).save_pretrained(folders[-1])
    output = tmp_path / "soup"
    arguments = ["--model", *folders, "--weights", "0.25", "0.75", "--output", output]
    run = subprocess.run([sys.executable, SCRIPT, *arguments], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    loaded = ViTAStereoModel.from_pretrained(output).state_dict()
    torch.testing.assert_close(loaded, average_weights(folders, [0.25, 0.75]).state_dict())

    stored = (output / "model.safetensors").read_bytes()
    code, stderr = run_script_in_process(monkeypatch, capsys, *arguments)
    assert code == 2 and "--overwrite" in stderr
    assert (output / "model.safetensors").read_bytes() == stored

    code, stderr = run_script_in_process(
        monkeypatch, capsys, "--model", folders[0], tmp_path, "--output", tmp_path / "other"
    )
    assert code == 2 and f"not a model folder (no config.json): {tmp_path}" in stderr

    code, stderr = run_script_in_process(monkeypatch, capsys, *arguments[:-1], folders[0] / "config.json")
    assert code == 2 and "is a file, not a folder" in stderr


def test_the_average_is_a_model_folder_with_its_processor_in_the_umask_mode(tmp_path):
    """`AutoImageProcessor.from_pretrained` works on the script's output, whose files are 0644 under umask 022."""
    folders = [tmp_path / "model0", tmp_path / "model1"]
    for seed, folder in enumerate(folders):
        tiny_model(seed).save_pretrained(folder)
    previous = os.umask(0o022)
    try:
        assert load_script(SCRIPT).main(["--model", *map(str, folders), "--output", str(tmp_path / "soup")]) == 0
    finally:
        os.umask(previous)
    assert isinstance(AutoImageProcessor.from_pretrained(tmp_path / "soup"), ViTAStereoImageProcessor)
    modes = {path.name: oct(stat.S_IMODE(path.stat().st_mode)) for path in (tmp_path / "soup").iterdir()}
    assert modes == {"config.json": "0o644", "model.safetensors": "0o644", "preprocessor_config.json": "0o644"}
