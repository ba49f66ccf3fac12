"""The disparity rules of `vitas_hf.disparity`, for torch tensors and numpy arrays alike."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vitas_hf.disparity import (
    check_depth_camera,
    depth_edge_mask,
    depth_to_disparity,
    disparity_to_depth,
    thin_structure_mask,
    valid_disparity_mask,
)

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


def slanted_plane(height: int = 30, width: int = 50) -> np.ndarray:
    """A plane whose disparity grows by 0.5 px per column and 0.25 px per row: no edge, nothing thin."""
    rows, cols = np.mgrid[:height, :width].astype(np.float32)
    return 20 + 0.5 * cols + 0.25 * rows


@pytest.mark.parametrize("as_map", [torch.tensor, np.array], ids=["torch", "numpy"])
def test_depth_edges_are_jumps_between_known_neighbours_grown_by_the_radius(as_map):
    disparity = slanted_plane()
    disparity[:, 30:] += 5.0  # a step between columns 29 and 30
    disparity[:, 45:] = 0.0  # unknown: no edge at column 45
    edges = depth_edge_mask(as_map(disparity), jump=1.0, radius=2)
    assert type(edges) is type(as_map(disparity))
    assert np.asarray(edges).any(axis=0).nonzero()[0].tolist() == list(range(27, 33))
    assert np.asarray(edges).all(axis=0).sum() == 6
    assert not np.asarray(depth_edge_mask(as_map(slanted_plane()))).any()


@pytest.mark.parametrize("as_map", [torch.tensor, np.array], ids=["torch", "numpy"])
def test_thin_structures_are_near_strokes_narrower_than_the_square(as_map):
    disparity = slanted_plane(40, 60)
    disparity[:, 10:13] += 20  # a rod 3 px wide
    disparity[5:8, 20:] += 20  # a bar 3 px high
    disparity[20:35, 30:45] += 20  # a block 15 px wide: not thin
    disparity[:, 50:53] += 0.5  # a ridge too shallow to count
    thin = np.asarray(thin_structure_mask(as_map(disparity), max_width=5, jump=1.0))
    expected = np.zeros_like(thin)
    expected[:, 10:13] = expected[5:8, 20:] = True
    np.testing.assert_array_equal(thin, expected)
    assert not np.asarray(thin_structure_mask(as_map(slanted_plane()))).any()


def test_sparse_ground_truth_makes_no_thin_structure_and_no_edge():
    """Ground truth known at every third pixel only (as from a LiDAR): its isolated pixels are neither."""
    disparity = slanted_plane()
    disparity[np.arange(disparity.size).reshape(disparity.shape) % 3 != 0] = 0.0
    assert not thin_structure_mask(disparity).any() and not depth_edge_mask(disparity).any()
