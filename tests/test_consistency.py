"""The left-right check on known disparities, and the pipeline's `lr_check` (one batch with the flip-and-swap pair)."""

from __future__ import annotations

import numpy as np
import PIL.Image
import pytest
import torch

from vitas_hf import StereoMatchingPipeline
from vitas_hf.consistency import flip_view, left_right_consistency

HEIGHT, WIDTH = 6, 64


def box_scene() -> tuple[torch.Tensor, torch.Tensor]:
    """Background at 4 px, a box at 10 px on columns 30-49 of the left view (20-39 of the right view)."""
    left = torch.full((HEIGHT, WIDTH), 4.0)
    left[:, 30:50] = 10.0
    right = torch.full((HEIGHT, WIDTH), 4.0)
    right[:, 20:40] = 10.0
    return left, right


def test_occluded_outside_and_inconsistent_pixels_are_rejected():
    left, right = box_scene()
    valid = left_right_consistency(left, right)
    expected = torch.ones(HEIGHT, WIDTH, dtype=torch.bool)
    expected[:, :4] = False  # their match is left of the right image
    expected[:, 24:30] = False  # background hidden behind the box in the right view
    torch.testing.assert_close(valid, expected)

    right[:, 50:55] += 1.5  # the right view disagrees with the background matching there (left columns 54-58)
    left[0, 60], left[1, 60], left[2, 60] = float("nan"), -1.0, 0.0
    valid = left_right_consistency(left, right)
    assert not valid[:, 54:59].any() and valid[:, 59].all()
    assert not valid[:3, 60].any() and valid[3:, 60].all()
    assert left_right_consistency(left, right, threshold=2.0)[:, 54:59].all()


def test_batched_maps_and_sub_pixel_matches():
    left = torch.full((2, HEIGHT, WIDTH), 4.5)
    right = torch.full((2, HEIGHT, WIDTH), 4.5)
    right[1, :, 10] = 7.0  # left column 14.5 -> between right columns 10 and 11: interpolated 5.75, off by 1.25
    valid = left_right_consistency(left, right)
    assert valid.shape == (2, HEIGHT, WIDTH)
    assert valid[0, :, 5:].all() and not valid[0, :, :5].any()
    assert not valid[1, :, 14].any() and not valid[1, :, 15].any() and valid[1, :, 16].all()


def test_flip_view_mirrors_every_kind_of_view():
    array = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(flip_view(array), array[:, ::-1])
    np.testing.assert_array_equal(np.asarray(flip_view(PIL.Image.fromarray(array))), array[:, ::-1])
    tensor = torch.from_numpy(array).permute(2, 0, 1)
    torch.testing.assert_close(flip_view(tensor), tensor.flip(-1))


def test_pipeline_lr_check_runs_one_batch_of_two_pairs_and_masks_depth(model):
    stereo = StereoMatchingPipeline(model=model, device="cpu")
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (40, 90, 3), dtype=np.uint8) for _ in range(2))
    batches = []
    hook = model.register_forward_hook(
        lambda module, args, kwargs, output: batches.append(kwargs["pixel_values_left"].shape[0]), with_kwargs=True
    )
    try:
        result = stereo((left, right), lr_check=True, focal_length=100.0, baseline=0.5)
    finally:
        hook.remove()
    assert batches == [2]
    plain = stereo((left, right))
    torch.testing.assert_close(result["predicted_disparity"], plain["predicted_disparity"], atol=2e-3, rtol=0)
    mirrored = stereo((flip_view(right), flip_view(left)))["predicted_disparity"].flip(-1)
    expected = left_right_consistency(plain["predicted_disparity"], mirrored, 1.0)
    valid = result["valid_mask"]
    assert valid.dtype == torch.bool and valid.shape == (40, 90)
    assert (valid != expected).float().mean() < 0.01
    assert (result["depth"][~valid] == 0).all()
    loose = stereo((left, right), lr_check=1000.0)  # only the rules "positive" and "inside the right image" are left
    disparity = loose["predicted_disparity"]
    torch.testing.assert_close(loose["valid_mask"], (disparity > 0) & (torch.arange(90) >= disparity))
    assert "valid_mask" not in stereo((left, right), lr_check=False)
    for threshold in (-1, 0):  # 0 would keep only bit-equal disparities
        with pytest.raises(ValueError, match="lr_check must be True or a positive threshold"):
            stereo((left, right), lr_check=threshold)
