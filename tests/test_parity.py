"""Parity with the official ViTAS + IGEV implementation on the tiny fixture in `tests/fixtures/vitas_igev_tiny/`.

The fixture's state dict is rebuilt from its manifest (`tests/fixtures/weights.py`), written as a Lightning
checkpoint, converted with the library's converter, and the converted model must reproduce every recorded tensor.
"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from tests.helpers import FIXTURES, fixture_config, official_fixture, relative_error, write_lightning_checkpoint
from vitas_hf.conversion import convert_checkpoint, convert_state_dict

FIXTURE = FIXTURES / "vitas_igev_tiny"


@pytest.fixture(scope="module")
def parity(tmp_path_factory):
    """Converts the fixture checkpoint, runs it in eval mode on the fixture pair, and backpropagates the loss."""
    manifest, official = official_fixture()
    tmp = tmp_path_factory.mktemp("parity")
    checkpoint = tmp / "vitas_tiny.ckpt"
    write_lightning_checkpoint(official, checkpoint)
    config_dir = tmp / "config"
    fixture_config(manifest).save_pretrained(config_dir)

    model = convert_checkpoint(checkpoint, tmp / "converted", config=config_dir)
    expected = load_file(FIXTURE / "expected.safetensors")
    output = model(
        expected["pixel_values_left"],
        expected["pixel_values_right"],
        num_iterations=manifest["input"]["iters"],
        labels=expected["disparity_gt"],
        output_hidden_states=True,
    )
    output.loss.backward()
    gradients = {key: param.grad for key, param in model.named_parameters()}
    return manifest, official, expected, output, gradients, model


def test_backbone_maps(parity):
    _, _, expected, output, _, _ = parity
    for index, feature in enumerate(output.backbone_feature_maps):
        assert relative_error(feature, expected[f"backbone_feature_{index}"]) <= 1e-4


def test_feature_pyramids(parity):
    _, _, expected, output, _, _ = parity
    for view, pyramid in (("left", output.feature_pyramid_left), ("right", output.feature_pyramid_right)):
        for level, feature in enumerate(pyramid):
            assert relative_error(feature, expected[f"pyramid_{view}_{level}"]) <= 1e-4, (view, level)


def test_disparities(parity):
    _, _, expected, output, _, _ = parity
    assert relative_error(output.initial_disparity, expected["disparity_init"][:, 0]) <= 1e-4
    assert len(output.disparity_predictions) == 4
    for index, disparity in enumerate(output.disparity_predictions):
        assert relative_error(disparity, expected[f"disparity_iter_{index}"][:, 0]) <= 1e-4, index
    final_error = (output.predicted_disparity - expected["disparity_final"][:, 0]).abs().max().item()
    assert final_error <= 1e-3


def test_loss(parity):
    _, _, expected, output, _, _ = parity
    assert relative_error(output.loss.detach().reshape(1), expected["loss"]) <= 1e-5


def test_gradients(parity):
    manifest, official, expected, _, gradients, _ = parity
    for source_key in manifest["grad_keys"]:
        # map the official key through the converter, with the gradient standing in for the weight
        mapped, unmapped = convert_state_dict({source_key: official[source_key]})
        assert not unmapped
        gradient = torch.cat([gradients[target] for target in mapped], dim=0)
        assert relative_error(gradient, expected[f"grad.{source_key}"]) <= 1e-3, source_key


def test_inference_path(parity):
    """The inference path (no labels, only the last iteration upsampled) gives the same final disparity."""
    manifest, _, expected, _, _, model = parity
    with torch.no_grad():
        output = model(
            expected["pixel_values_left"], expected["pixel_values_right"], num_iterations=manifest["input"]["iters"]
        )
    assert output.initial_disparity is None and output.disparity_predictions is None
    assert (output.predicted_disparity - expected["disparity_final"][:, 0]).abs().max().item() <= 1e-3
