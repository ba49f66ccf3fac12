"""`scripts/train_confidence_head.py`: fits the learned confidence on synthetic scenes and writes it into the model
folder, leaving every other weight as it was; a folder with a head is refused unless `--overwrite`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.helpers import load_script, random_pair, tiny_model
from vitas_hf import ViTAStereoModel

SCRIPT = load_script(Path(__file__).parents[1] / "scripts" / "train_confidence_head.py")
ARGUMENTS = ["--scenes", "1", "--height", "64", "--width", "128", "--max-disparity", "32", "--steps", "3"]


def test_writes_the_head_into_the_folder_and_keeps_the_rest(tmp_path, capsys):
    folder = tmp_path / "model"
    tiny_model().save_pretrained(folder)
    before = load_file(folder / "model.safetensors")
    SCRIPT.main(["--model", str(folder), *ARGUMENTS, "--threads", "1"])
    assert "wrote the confidence head" in capsys.readouterr().out

    after = load_file(folder / "model.safetensors")
    head = {key for key in after if key.startswith("backend.confidence_head.")}
    assert head and set(after) - head == set(before)
    assert all(torch.equal(after[key], before[key]) for key in before)
    assert json.loads((folder / "config.json").read_text())["igev_confidence_head"] is True
    model = ViTAStereoModel.from_pretrained(folder).eval()
    assert after["backend.confidence_head.layers.0.weight"].abs().max() > 0
    assert torch.equal(
        model.backend.confidence_head.layers[0].weight, after["backend.confidence_head.layers.0.weight"]
    )
    with torch.no_grad():
        output = model(*random_pair(), num_iterations=1, output_confidence=True)
    assert output.confidence.shape == (1, 64, 128) and output.confidence.std() > 0  # weights written, not zeroed

    with pytest.raises(SystemExit, match="already has a confidence head; pass --overwrite"):
        SCRIPT.main(["--model", str(folder), *ARGUMENTS])
