"""The GMStereo back end: its sizes, the sequence it supervises, and the head against GMStereo's public code.

The parity numbers in `fixtures/gmstereo_head/` were made by running autonomousvision/unimatch (GMStereo) outside
this repository on a fixed 2-level feature pyramid, with its CNN and transformer bypassed, the 1x1 projections
applied first, and every weight from `fixtures/weights.py` (see `fixtures/README.md`).
"""

from __future__ import annotations

import json

import pytest
import torch
from huggingface_hub.errors import StrictDataclassClassValidationError
from safetensors.torch import load_file

from tests.helpers import FIXTURES, random_pair, recipe_weights, relative_error, tiny_config, tiny_model
from vitas_hf import ViTAStereoConfig
from vitas_hf.backends import FeaturePyramid, GMStereoBackend

FIXTURE = FIXTURES / "gmstereo_head"
TINY = dict(backend="gmstereo", gmstereo_feature_channels=32)


def test_config_defaults():
    config = ViTAStereoConfig(backend="gmstereo")
    assert (config.train_iterations, config.eval_iterations, config.loss_gamma) == (3, 3, 0.9)
    assert config.gmstereo_num_scales == 2 and config.gmstereo_regression_refinement
    assert ViTAStereoConfig().train_iterations == 22  # IGEV keeps its own


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(gmstereo_num_scales=5), "gmstereo_num_scales must be 1 to 4"),
        (dict(gmstereo_feature_channels=0), "gmstereo_feature_channels must be positive"),
        (dict(gmstereo_correlation_radius=0), "gmstereo_correlation_radius must be at least 1"),
        (dict(gmstereo_propagation_radius=0), "gmstereo_propagation_radius must be at least 1"),
    ],
)
def test_inconsistent_sizes_raise(overrides, message):
    with pytest.raises(StrictDataclassClassValidationError, match=message):
        tiny_config(**{**TINY, **overrides})


@pytest.mark.parametrize(("num_scales", "refine", "num_predictions"), [(2, True, 7), (2, False, 4), (1, True, 5)])
def test_training_mode_returns_the_supervised_sequence(num_scales, refine, num_predictions):
    """Per scale the matching and the propagation, then each refinement step (or one convex upsampling)."""
    model = tiny_model(**TINY, gmstereo_num_scales=num_scales, gmstereo_regression_refinement=refine).train()
    left, right = random_pair()
    output = model(left, right, num_iterations=3, labels=torch.rand(1, 64, 128) * 30)
    assert len(output.disparity_predictions) == num_predictions
    assert all(p.shape == (1, 64, 128) and (p >= 0).all() for p in output.disparity_predictions)  # clamped at 0
    assert torch.equal(output.initial_disparity, output.disparity_predictions[0])
    assert torch.equal(output.predicted_disparity, output.disparity_predictions[-1])
    assert output.loss.ndim == 0 and torch.isfinite(output.loss)


@pytest.fixture(scope="module")
def reference():
    return json.loads((FIXTURE / "manifest.json").read_text()), load_file(FIXTURE / "expected.safetensors")


@pytest.mark.parametrize(("refine", "prefix", "num_predictions"), [(True, "regrefine_", 7), (False, "plain_", 4)])
def test_head_matches_the_reference(reference, refine, prefix, num_predictions):
    manifest, expected = reference
    fine_channels = manifest["sdm_channels_fine"]
    config = tiny_config(
        backend="gmstereo",
        sdm_channels=[*fine_channels, 32, 32],
        gmstereo_feature_channels=manifest["feature_channels"],
        gmstereo_num_scales=manifest["num_scales"],
        gmstereo_correlation_radius=manifest["correlation_radius"],
        gmstereo_propagation_radius=manifest["propagation_radius"],
        gmstereo_regression_refinement=refine,
        max_disparity=manifest["max_disparity"],
        loss_gamma=manifest["loss_gamma"],
    )
    head = GMStereoBackend(config)
    head.load_state_dict(recipe_weights(head))
    levels = range(manifest["num_scales"])
    pyramid = FeaturePyramid(
        left=[expected[f"pyramid_left_{level}"] for level in levels],
        right=[expected[f"pyramid_right_{level}"] for level in levels],
    )
    images = torch.zeros(1, 3, *manifest["input_size"])  # only their size is read
    iterations = manifest["num_reg_refine"]

    output = head(pyramid, images, images, iterations, output_all=True)
    assert len(output.disparity_predictions) == num_predictions
    for index, disparity in enumerate(output.disparity_predictions):
        torch.testing.assert_close(disparity, expected[f"{prefix}disparity_{index}"], rtol=0, atol=1e-3)
    loss = head.loss(output, expected["disparity_gt"])
    torch.testing.assert_close(loss.detach().reshape(1), expected[f"{prefix}loss"], rtol=1e-5, atol=0)
    loss.backward()
    parameters = dict(head.named_parameters())
    gradients = {
        key.removeprefix(f"{prefix}grad."): value
        for key, value in expected.items()
        if key.startswith(f"{prefix}grad.")
    }
    assert gradients
    for key, gradient in gradients.items():
        # float32 rounding moves ReLU / softmax boundaries: up to 1.7e-3 here, 3e-7 with both sides in float64
        assert relative_error(parameters[key].grad, gradient) <= 5e-3, key
    with torch.no_grad():
        final = head.eval()(pyramid, images, images, iterations).predicted_disparity
    assert (final - expected[f"{prefix}disparity_final"]).abs().max() <= 1e-3
