"""The model that ships in models/: it loads every documented way, is the CLI default, and predicts well on held-out
synthetic scenes (random weights are about 100 px off there, so these checks fail for an untrained model)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import torch
from transformers import AutoImageProcessor, AutoModel, pipeline

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.cli import main as cli_main
from vitas_hf.data.datasets import StereoTransform, load_stereo_records
from vitas_hf.data.io import read_pfm
from vitas_hf.predict import SHIPPED_MODEL

MOTORCYCLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "motorcycle"


@pytest.fixture(scope="module")
def shipped() -> ViTAStereoModel:
    return ViTAStereoModel.from_pretrained(SHIPPED_MODEL).eval()


def test_shipped_model_loads_in_float32_through_the_auto_classes(shipped):
    assert next(shipped.parameters()).dtype == torch.float32
    # every stored tensor lands in a parameter, by name: a renamed module would silently keep random weights
    _, loading_info = ViTAStereoModel.from_pretrained(SHIPPED_MODEL, output_loading_info=True)
    assert loading_info["missing_keys"] == loading_info["unexpected_keys"] == loading_info["mismatched_keys"] == set()
    assert isinstance(AutoModel.from_pretrained(SHIPPED_MODEL), ViTAStereoModel)
    assert isinstance(AutoImageProcessor.from_pretrained(SHIPPED_MODEL), ViTAStereoImageProcessor)
    assert (SHIPPED_MODEL / "README.md").is_file()  # the model card


@pytest.mark.slow  # the shipped model's 16 iterations on two held-out scenes, about 6 s
def test_shipped_model_is_accurate_on_held_out_synthetic_scenes(shipped):
    # The evaluation split (seeds never used in training) at the size of the training run's validation.
    records = load_stereo_records("synthetic", None, "eval", num_samples=2, height=192, width=448, max_disparity=96)
    batch = StereoTransform()(records[:])
    with torch.inference_mode():
        prediction = shipped(torch.stack(batch["left"]), torch.stack(batch["right"])).predicted_disparity
    error = (prediction - torch.stack(batch["disparity"])).abs()
    assert error.mean() < 4.0  # 2.15 px over the 24 validation scenes (224 x 512) when it was chosen
    assert (error > 3).float().mean() < 0.3


def test_predict_without_model_uses_the_shipped_one(tmp_path):
    left = np.asarray(PIL.Image.open(MOTORCYCLE / "im0.png"))[200:328, 300:556]
    right = np.asarray(PIL.Image.open(MOTORCYCLE / "im1.png"))[200:328, 300:556]
    PIL.Image.fromarray(left).save(tmp_path / "left.png")
    PIL.Image.fromarray(right).save(tmp_path / "right.png")
    code = cli_main(
        [
            "predict",
            "--left",
            str(tmp_path / "left.png"),
            "--right",
            str(tmp_path / "right.png"),
            "--output",
            str(tmp_path / "out"),
            "--num-iterations",
            "4",
        ]
    )
    assert code == 0
    disparity = read_pfm(tmp_path / "out" / "left_disp.pfm")
    assert disparity.shape == (128, 256) and np.isfinite(disparity).all()
    stereo = pipeline("stereo-matching", model=str(SHIPPED_MODEL))
    again = stereo((left, right), num_iterations=4)["predicted_disparity"].numpy()
    np.testing.assert_allclose(again, disparity, atol=1e-3)
