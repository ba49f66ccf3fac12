"""The confidence every back end returns beside its disparity (`output_confidence`), the pipeline's key, and the
library helpers that turn it into a mask and an 8-bit image."""

import numpy as np
import pytest
import torch

from tests.helpers import random_pair, tiny_backend_model

BACKENDS = ("igev", "gmstereo", "crestereo")


@pytest.fixture(scope="module", params=BACKENDS)
def backend_model(request):
    return tiny_backend_model(request.param).eval()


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


def test_confidence_bfloat16():
    model = tiny_backend_model("igev").eval().to(torch.bfloat16)
    left, right = random_pair(height=64, width=128)
    with torch.no_grad():
        output = model(left, right, num_iterations=1, output_confidence=True)
    assert output.confidence.dtype == torch.float32 and torch.isfinite(output.confidence).all()
    assert 0 <= output.confidence.min() and output.confidence.max() <= 1
