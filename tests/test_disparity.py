"""The disparity rules of `vitas_hf.disparity`, for torch tensors and numpy arrays alike."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vitas_hf.disparity import check_depth_camera, depth_to_disparity, disparity_to_depth, valid_disparity_mask

VALUES = [10.0, 0.0, -2.0, float("nan"), float("inf"), 0.5, 192.0, 191.5]


@pytest.mark.parametrize("as_map", [torch.tensor, np.array], ids=["torch", "numpy"])
def test_valid_disparity_mask(as_map):
    disparity = as_map(VALUES)
    expected = [True, False, False, False, False, True, True, True]
    assert list(valid_disparity_mask(disparity).tolist()) == expected
    expected[6] = False  # at the bound: not counted
    assert list(valid_disparity_mask(disparity, max_disparity=192).tolist()) == expected
    assert type(valid_disparity_mask(disparity)) is type(disparity)


@pytest.mark.parametrize("as_map", [torch.tensor, np.array], ids=["torch", "numpy"])
def test_disparity_to_depth_is_finite_and_zero_where_invalid(as_map):
    depth = disparity_to_depth(as_map(VALUES[:6]), focal_length=100.0, baseline=0.5)
    np.testing.assert_array_equal(np.asarray(depth), [5.0, 0.0, 0.0, 0.0, 0.0, 100.0])


def test_disparity_to_depth_with_doffs_and_back():
    disparity = torch.tensor([[40.0, 0.0], [10.0, 3.0]])
    depth = disparity_to_depth(disparity, focal_length=1000.0, baseline=0.2, doffs=10.0)
    torch.testing.assert_close(depth, torch.tensor([[4.0, 0.0], [10.0, 200 / 13]]))
    torch.testing.assert_close(depth_to_disparity(depth, 1000.0, 0.2, doffs=10.0), disparity)
    # a negative doffs that makes `disparity + doffs` non-positive has no finite depth
    assert disparity_to_depth(np.array([2.0, 6.0]), 10.0, 1.0, doffs=-4.0).tolist() == [0.0, 5.0]


@pytest.mark.parametrize(
    ("camera", "message"),
    [((721.5, None), "needs both focal_length and baseline"), ((721.5, -0.5), "must be positive")],
)
def test_check_depth_camera(camera, message):
    check_depth_camera(None, None)
    check_depth_camera(721.5, 0.54)
    with pytest.raises(ValueError, match=message):
        check_depth_camera(*camera)
