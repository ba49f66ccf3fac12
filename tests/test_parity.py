"""Parity with the official ViTAS + IGEV implementation on the tiny fixture in `tests/fixtures/vitas_igev_tiny/`.

The fixture's state dict is rebuilt from its manifest (`tests/fixtures/weights.py`), written as a Lightning
checkpoint, converted with the library's converter, and the converted model must reproduce every recorded tensor.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from vitas_hf import ViTAStereoConfig
from vitas_hf.conversion import convert_checkpoint, convert_state_dict

FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "vitas_igev_tiny"


def _load_weights_module():
    spec = importlib.util.spec_from_file_location("parity_weights", FIXTURES / "weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fixture_config(manifest: dict) -> ViTAStereoConfig:
    """The sizes the manifest records, as a ViTAStereoConfig (hooks 0-based there, 1-based here)."""
    backbone, adapter, igev = manifest["backbone"], manifest["adapter"], manifest["igev"]
    return ViTAStereoConfig(
        backbone_config=dict(
            model_type="dinov2",
            hidden_size=backbone["embed_dim"],
            num_hidden_layers=backbone["depth"],
            num_attention_heads=backbone["num_heads"],
            patch_size=backbone["patch_size"],
            image_size=backbone["img_size"],
            mlp_ratio=backbone["mlp_ratio"],
            out_indices=[index + 1 for index in backbone["hooks_0_based_block_indices"]],
            apply_layernorm=True,
            reshape_hidden_states=True,
        ),
        sdm_hidden_channels=[adapter["sdm_mid_channels"]] * 3,
        sdm_channels=adapter["out_channels"],
        cam_num_splits=adapter["attn_splits"],
        cam_num_layers=adapter["cam_layers"],
        pafm_num_heads=adapter["pafm_heads"],
        max_disparity=igev["max_disp"],
        igev_hidden_dims=igev["hidden_dims"],
        igev_correlation_levels=igev["corr_levels"],
        igev_correlation_radius=igev["corr_radius"],
        igev_num_gru_layers=igev["n_gru_layers"],
    )


def relative_error(actual: torch.Tensor, expected: torch.Tensor) -> float:
    return ((actual - expected).norm() / expected.norm().clamp(min=1e-12)).item()


@pytest.fixture(scope="module")
def parity(tmp_path_factory):
    """Converts the fixture checkpoint, runs it in eval mode on the fixture pair, and backpropagates the loss."""
    manifest = json.loads((FIXTURE / "manifest.json").read_text())
    official = _load_weights_module().state_dict_from_manifest(manifest["state_dict"])
    tmp = tmp_path_factory.mktemp("parity")
    checkpoint = tmp / "vitas_tiny.ckpt"
    torch.save({"state_dict": {f"model.{key}": value for key, value in official.items()}}, checkpoint)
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
