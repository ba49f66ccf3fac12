"""The CREStereo back end: its iteration counts, the cascades it supervises, and the head against CREStereo's public
PyTorch port.

The parity numbers in `fixtures/crestereo_head/` were made by running ibaiGorordo/CREStereo-Pytorch (a port of
megvii-research/CREStereo) outside this repository: its cascade on a fixed 3-level feature pyramid, projected by the
1x1 convs, with every weight from `fixtures/weights.py` (see `fixtures/README.md`).
"""

from __future__ import annotations

import json

import pytest
import torch
from huggingface_hub.errors import StrictDataclassClassValidationError
from safetensors.torch import load_file

from tests.helpers import FIXTURES, random_pair, recipe_weights, relative_error, tiny_config, tiny_model
from vitas_hf import ViTAStereoConfig
from vitas_hf.backends import CREStereoBackend, FeaturePyramid

FIXTURE = FIXTURES / "crestereo_head"


def test_config_defaults_and_iteration_counts():
    config = ViTAStereoConfig(backend="crestereo")
    assert (config.train_iterations, config.eval_iterations, config.loss_gamma) == (10, 20, 0.8)
    with pytest.raises(StrictDataclassClassValidationError, match="at least 2"):
        tiny_config(backend="crestereo", train_iterations=1)
    model = tiny_model(backend="crestereo")
    left, right = random_pair()
    with pytest.raises(ValueError, match="num_iterations >= 2"):
        model(left, right, num_iterations=1)


def test_training_mode_supervises_every_step_of_the_three_cascades():
    model = tiny_model(backend="crestereo").train()
    left, right = random_pair()
    output = model(left, right, num_iterations=5, labels=torch.rand(1, 64, 128) * 30)
    assert len(output.disparity_predictions) == 2 + 2 + 5  # 1/16, 1/8, then 1/4
    assert torch.equal(output.initial_disparity, output.disparity_predictions[0])


@pytest.fixture(scope="module")
def reference():
    return json.loads((FIXTURE / "manifest.json").read_text()), load_file(FIXTURE / "expected.safetensors")


def test_head_matches_the_reference(reference):
    manifest, expected = reference
    config = tiny_config(
        backend="crestereo",
        sdm_channels=[*manifest["sdm_channels_fine"], 32],
        max_disparity=manifest["max_disparity"],
        loss_gamma=manifest["loss_gamma"],
    )
    head = CREStereoBackend(config)
    head.load_state_dict(recipe_weights(head))
    pyramid = FeaturePyramid(
        left=[expected[f"pyramid_left_{level}"] for level in range(3)],
        right=[expected[f"pyramid_right_{level}"] for level in range(3)],
    )
    images = torch.zeros(1, 3, *manifest["input_size"])  # only their size is read
    iterations = manifest["num_iterations"]

    output = head(pyramid, images, images, iterations, output_all=True)
    steps = zip(output.disparity_predictions, output.vertical_flow_predictions, strict=True)
    for index, (horizontal, vertical) in enumerate(steps):
        flow = expected[f"flow_{index}"]
        torch.testing.assert_close(horizontal, flow[:, 0], rtol=0, atol=1e-3)
        torch.testing.assert_close(vertical, flow[:, 1], rtol=0, atol=1e-3)
    assert index == iterations // 2 * 2 + iterations - 1
    loss = head.loss(output, expected["disparity_gt"])
    torch.testing.assert_close(loss.detach().reshape(1), expected["loss"], rtol=1e-5, atol=0)
    loss.backward()
    parameters = dict(head.named_parameters())
    gradients = {key.removeprefix("grad."): value for key, value in expected.items() if key.startswith("grad.")}
    assert gradients
    for key, gradient in gradients.items():
        assert relative_error(parameters[key].grad, gradient) <= 1e-3, key  # float32 rounding: up to 1.2e-4 here
    with torch.no_grad():
        final = head.eval()(pyramid, images, images, iterations).predicted_disparity
    assert (final - expected[f"flow_{index}"][:, 0]).abs().max() <= 1e-3
