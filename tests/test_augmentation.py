"""Training augmentation: rescaling keeps disparities right (dense and sparse), crops, colours, erasing, seeding."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vitas_hf import ViTAStereoImageProcessor
from vitas_hf.data.augmentation import ColorJitter, StereoAugmentation, StereoSample, resize_sample

NO_CHANGE = dict(color_jitter=None, erase_prob=0.0, scale_prob=0.0)


def make_sample(height=40, width=60, sparse=False, seed=0) -> StereoSample:
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    disparity = rng.uniform(1, 30, size=(height, width)).astype(np.float32)
    valid = rng.random((height, width)) < (0.3 if sparse else 1.0)
    valid[:, :10] = False  # an unknown region
    noc_valid = valid & (rng.random((height, width)) < 0.7)
    return StereoSample(left, left.copy(), np.where(valid, disparity, 0), valid, noc_valid, sparse=sparse)


def test_dense_rescaling_scales_disparity_and_never_blends_with_unknown_pixels():
    sample = make_sample()
    sample.disparity[sample.valid] = 8.0
    resized = resize_sample(sample, (60, 120))  # x2 horizontally, x1.5 vertically
    assert resized.left.shape == (60, 120, 3) and resized.disparity.shape == (60, 120)
    np.testing.assert_allclose(resized.disparity[resized.valid], 16.0, rtol=1e-5)
    assert (resized.disparity[~resized.valid] == 0).all()
    assert resized.valid[:, 25:].all() and not resized.valid[:, :19].any()
    assert not (resized.noc_valid & ~resized.valid).any()


@pytest.mark.parametrize("size", [(52, 77), (37, 50), (80, 150)])  # enlarged, shrunk, stretched
def test_dense_rescaling_never_blends_a_thin_structure_with_its_background(size):
    """A 2-px rod at 40 px in front of a slanted background: every resized label is the rod's or the background's
    (bilinear across the edge would give values between them), and the slanted background is interpolated as cv2."""
    ys, xs = np.mgrid[0:40, 0:60].astype(np.float32)
    background = 5 + 0.2 * xs + 0.1 * ys
    disparity = background.copy()
    disparity[:, 30:32] = 40.0
    disparity[12:14, :] = 40.0
    sample = StereoSample(
        np.zeros((40, 60, 3), np.uint8), np.zeros((40, 60, 3), np.uint8), disparity, np.ones((40, 60), bool)
    )
    resized = resize_sample(sample, size)
    scale_x = size[1] / 60
    expected_background = cv2.resize(background, size[::-1], interpolation=cv2.INTER_LINEAR) * scale_x
    is_rod = np.abs(resized.disparity - 40 * scale_x) < 1e-3
    is_background = np.abs(resized.disparity - expected_background) < 0.2 * scale_x + 1e-3  # a contributor's value
    assert resized.valid.all() and (is_rod | is_background).all()
    # the rod keeps its width, about 2 px scaled, along each row away from the horizontal bar
    row = resized.disparity[size[0] // 2 + 6]
    assert abs((np.abs(row - 40 * scale_x) < 1e-3).sum() - 2 * scale_x) <= 1
    smooth = ~(is_rod | cv2.dilate(is_rod.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool))
    np.testing.assert_allclose(resized.disparity[smooth], expected_background[smooth], rtol=1e-4)


def test_sparse_rescaling_moves_points_without_inventing_values():
    sample = make_sample(sparse=True)
    resized = resize_sample(sample, (80, 150))  # x2.5 horizontally, x2 vertically: no two points collide
    assert resized.valid.sum() == sample.valid.sum()
    ys, xs = np.nonzero(sample.valid)
    new_ys, new_xs = np.round((ys + 0.5) * 2 - 0.5).astype(int), np.round((xs + 0.5) * 2.5 - 0.5).astype(int)
    np.testing.assert_allclose(resized.disparity[new_ys, new_xs], sample.disparity[ys, xs] * 2.5, rtol=1e-6)
    np.testing.assert_array_equal(resized.noc_valid[new_ys, new_xs], sample.noc_valid[ys, xs])

    shrunk = resize_sample(sample, (20, 30))
    inputs = set(np.round(sample.disparity[sample.valid] * 0.5, 4))
    assert set(np.round(shrunk.disparity[shrunk.valid], 4)) <= inputs  # only moved values, none interpolated
    assert 0 < shrunk.valid.sum() <= sample.valid.sum()


def test_random_rescale_multiplies_disparity_by_the_horizontal_factor():
    sample = make_sample()
    sample.disparity[sample.valid] = 5.0
    augmentation = StereoAugmentation(
        crop_size=None, color_jitter=None, erase_prob=0, scale_range=(1, 1), stretch_prob=0
    )
    out = augmentation(sample, np.random.default_rng(0))
    assert out.size == (80, 120)
    np.testing.assert_allclose(out.disparity[out.valid], 10.0, rtol=1e-5)


def test_crop_takes_the_same_window_everywhere_and_small_images_are_enlarged():
    sample = make_sample(height=40, width=60)
    out = StereoAugmentation(crop_size=(16, 32), **NO_CHANGE)(sample, np.random.default_rng(1))
    assert out.left.shape == (16, 32, 3)
    matches = [
        (y, x)
        for y in range(40 - 16 + 1)
        for x in range(60 - 32 + 1)
        if np.array_equal(sample.left[y : y + 16, x : x + 32], out.left)
    ]
    assert len(matches) == 1
    (y, x) = matches[0]
    np.testing.assert_array_equal(out.disparity, sample.disparity[y : y + 16, x : x + 32])
    np.testing.assert_array_equal(out.noc_valid, sample.noc_valid[y : y + 16, x : x + 32])
    enlarged = StereoAugmentation(crop_size=(64, 128), **NO_CHANGE)(sample, np.random.default_rng(1))
    assert enlarged.left.shape == (64, 128, 3)


def test_color_changes_are_symmetric_unless_asymmetric():
    sample = make_sample()
    symmetric = StereoAugmentation(crop_size=None, asymmetric_color_prob=0.0, erase_prob=0, scale_prob=0)
    out = symmetric(sample, np.random.default_rng(0))
    np.testing.assert_array_equal(out.left, out.right)
    assert not np.allclose(out.left, sample.left)
    asymmetric = StereoAugmentation(crop_size=None, asymmetric_color_prob=1.0, erase_prob=0, scale_prob=0)
    out = asymmetric(sample, np.random.default_rng(0))
    assert not np.allclose(out.left, out.right)
    identity = ColorJitter.apply(sample.left, (1.0, 1.0, 1.0, 0.0, 1.0))
    np.testing.assert_allclose(identity, sample.left, atol=1e-3)
    gamma = ColorJitter.apply(sample.left, (1.0, 1.0, 1.0, 0.0, 2.0))
    np.testing.assert_allclose(gamma, 255 * (sample.left / 255.0) ** 2, rtol=1e-4, atol=1e-3)


def test_erasing_touches_only_the_right_image():
    sample = make_sample()
    out = StereoAugmentation(crop_size=None, color_jitter=None, scale_prob=0, erase_prob=1.0, erase_size=(5, 10))(
        sample, np.random.default_rng(0)
    )
    np.testing.assert_array_equal(out.left, sample.left)
    changed = (out.right != sample.right).any(-1)
    assert changed.any()
    np.testing.assert_allclose(
        out.right[changed], np.broadcast_to(sample.right.reshape(-1, 3).mean(0), (changed.sum(), 3))
    )
    assert sample.right.dtype == np.uint8  # the input sample is not modified


def test_erasing_a_white_view_keeps_it_white_and_in_the_processors_range():
    """A float32 mean of 224 x 512 white pixels is 255.43: the erased boxes must still be 255."""
    sample = make_sample(224, 512)
    sample = StereoSample(
        sample.left, np.full_like(sample.left, 255), sample.disparity, sample.valid, sample.noc_valid
    )
    out = StereoAugmentation(crop_size=None, color_jitter=None, scale_prob=0, erase_prob=1.0)(
        sample, np.random.default_rng(0)
    )
    assert out.right.max() == 255.0 and out.right.min() == 255.0
    ViTAStereoImageProcessor()(out.left, out.right, rescale_factor=1 / 255, do_pad=False)  # refuses values over 1


@pytest.mark.parametrize("sparse", [False, True])
def test_the_generator_seed_reproduces_a_sample(sparse):
    sample = make_sample(sparse=sparse)
    augmentation = StereoAugmentation(crop_size=(24, 40), erase_size=(5, 10))
    first = augmentation(sample, np.random.default_rng(7))
    again = augmentation(sample, np.random.default_rng(7))
    other = augmentation(sample, np.random.default_rng(8))
    for name in ("left", "right", "disparity", "valid", "noc_valid"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.left, other.left)
