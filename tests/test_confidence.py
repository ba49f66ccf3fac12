"""The confidence every back end returns beside its disparity (`output_confidence`), the pipeline's key, and the
library helpers that turn it into a mask and an 8-bit image."""

import cv2
import numpy as np
import pytest
import torch

from tests.helpers import random_pair, tiny_backend_model
from vitas_hf import StereoMatchingPipeline, ViTAStereoImageProcessor
from vitas_hf.backends.confidence_head import NUM_CONFIDENCE_FEATURES, confidence_features, occlusion_depth
from vitas_hf.confidence import CONFIDENCE_PNG_SCALE, check_min_confidence, confidence_mask, save_confidence_png

MODELS = {
    "igev": ("igev", {}),
    "igev-learned-head": ("igev", {"igev_confidence_head": True}),
    "gmstereo": ("gmstereo", {}),
    "crestereo": ("crestereo", {}),
}
"""Each back end's confidence, and IGEV's learned head (random weights: the contract, not the quality)."""


@pytest.fixture(scope="module", params=MODELS.values(), ids=MODELS.keys())
def backend_model(request):
    backend, overrides = request.param
    return tiny_backend_model(backend, **overrides).eval()


def test_confidence_in_unit_range_and_disparity_unchanged(backend_model):
    left, right = random_pair(batch_size=2, height=64, width=128)
    with torch.no_grad():
        plain = backend_model(left, right, num_iterations=2)
        with_confidence = backend_model(left, right, num_iterations=2, output_confidence=True)
    assert plain.confidence is None
    confidence = with_confidence.confidence
    assert confidence.shape == (2, 64, 128) and confidence.dtype == torch.float32
    assert confidence.min() >= 0 and confidence.max() <= 1 and confidence.std() > 0
    assert torch.equal(with_confidence.predicted_disparity, plain.predicted_disparity)


def test_confidence_with_auto_iterations(backend_model):
    left, right = random_pair(batch_size=2, height=64, width=128)
    with torch.no_grad():
        output = backend_model(left, right, num_iterations="auto", max_iterations=3, output_confidence=True)
    assert output.confidence.shape == (2, 64, 128)


@pytest.mark.parametrize("learned_head", [False, True])
def test_confidence_bfloat16(learned_head):
    model = tiny_backend_model("igev", igev_confidence_head=learned_head).eval().to(torch.bfloat16)
    left, right = random_pair(height=64, width=128)
    with torch.no_grad():
        output = model(left, right, num_iterations=1, output_confidence=True)
    assert output.confidence.dtype == torch.float32 and torch.isfinite(output.confidence).all()
    assert 0 <= output.confidence.min() and output.confidence.max() <= 1


def test_pipeline_returns_confidence_at_the_original_size(model):
    stereo = StereoMatchingPipeline(model=model, image_processor=ViTAStereoImageProcessor(), device="cpu")
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (41, 91, 3), dtype=np.uint8) for _ in range(2))  # odd: padded, cropped
    for options in ({}, {"max_size": 64}, {"lr_check": True}):
        result = stereo((left, right), dtype="float32", **options)
        confidence = result["confidence"]
        assert confidence.shape == (41, 91) and confidence.dtype == torch.float32
        assert 0 <= confidence.min() and confidence.max() <= 1


def test_post_process_crops_and_resizes_the_confidence():
    processor = ViTAStereoImageProcessor()
    disparity = torch.full((1, 64, 128), 10.0)
    confidence = torch.rand(1, 64, 128)
    (result,) = processor.post_process_disparity(
        disparity, target_sizes=[(80, 200)], resized_sizes=[(40, 100)], confidence=confidence
    )
    assert result["confidence"].shape == (80, 200)
    torch.testing.assert_close(result["predicted_disparity"], torch.full((80, 200), 20.0))
    (cropped,) = processor.post_process_disparity(disparity, resized_sizes=[(40, 100)], confidence=confidence)
    assert torch.equal(cropped["confidence"], confidence[0, :40, :100])


def test_confidence_mask_combines_with_the_left_right_mask():
    confidence = torch.tensor([[0.2, 0.5], [0.9, 1.0]])
    assert confidence_mask(confidence, 0.5).tolist() == [[False, True], [True, True]]
    valid = torch.tensor([[True, True], [False, True]])
    assert confidence_mask(confidence, 0.5, valid).tolist() == [[False, True], [False, True]]


@pytest.mark.parametrize("value", [1.5, -0.1, float("nan")])
def test_min_confidence_outside_the_unit_range_is_refused(value):
    with pytest.raises(ValueError, match=r"min_confidence must lie in \[0, 1\]"):
        check_min_confidence(value)


def test_confidence_png_is_8_bit_on_the_documented_scale(tmp_path):
    confidence = torch.tensor([[0.0, 0.5], [1.0, 0.25]])
    path = save_confidence_png(confidence, tmp_path / "pair_confidence.png")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image.dtype == np.uint8 and image.tolist() == [[0, 128], [255, 64]]
    np.testing.assert_allclose(image / CONFIDENCE_PNG_SCALE, confidence.numpy(), atol=1 / 510)


def test_learned_head_is_off_by_default_and_its_weights_are_apart():
    plain = tiny_backend_model("igev")
    assert plain.backend.confidence_head is None  # released and converted checkpoints keep their keys
    with_head = tiny_backend_model("igev", igev_confidence_head=True)
    extra = set(with_head.state_dict()) - set(plain.state_dict())
    assert extra and all(key.startswith("backend.confidence_head.") for key in extra)


def test_confidence_features_see_a_wrong_disparity():
    """The head's inputs respond to the final disparity: a match that falls off the image and a warp that does not
    fit the views."""
    left, right = random_pair(height=32, width=64)
    probabilities = torch.softmax(torch.randn(1, 8, 8, 16), dim=1)
    initial = torch.full((1, 1, 8, 16), 0.75)
    right_disparity = torch.full((1, 32, 64), 3.0)  # random_pair shifts the right view by 3 px
    matching = (torch.randn(1, 8, 8, 16), torch.randn(1, 8, 8, 16))
    features = confidence_features(probabilities, initial, right_disparity, left, right, *matching)
    wrong = confidence_features(probabilities, initial, right_disparity + 9, left, right, *matching)
    assert features.shape == (1, NUM_CONFIDENCE_FEATURES, 32, 64)
    residual, inside = NUM_CONFIDENCE_FEATURES - 4, NUM_CONFIDENCE_FEATURES - 2
    assert wrong[:, residual, :, 20:].mean() > 2 * features[:, residual, :, 20:].mean()
    assert (wrong[:, inside, :, :5] < 0).all() and (features[:, inside, :, 5:] > 0).all()


def test_occlusion_depth_marks_the_background_a_nearer_object_hides():
    disparity = torch.tensor([[[2.0, 2.0, 2.0, 2.0, 6.0, 6.0, 6.0, 2.0]]])  # matches -2 -1 0 1 | -2 -1 0 | 5
    expected = torch.tensor([[[0.0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0]]])  # behind the object's first match, -2
    assert torch.equal(occlusion_depth(disparity), expected)
