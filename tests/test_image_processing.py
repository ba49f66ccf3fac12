"""ViTAStereoImageProcessor: conversion, normalisation, resize, padding, post-processing and input errors."""

from __future__ import annotations

import math

import numpy as np
import PIL.Image
import pytest
import torch
from transformers import AutoImageProcessor

from vitas_hf.image_processing_vitastereo import ViTAStereoImageProcessor

MEAN = torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1)


def random_image(height: int, width: int, channels: int = 3, seed: int = 0) -> np.ndarray:
    shape = (height, width) if channels == 0 else (height, width, channels)
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def normalised(image: np.ndarray) -> torch.Tensor:
    """The expected model input for an (H, W, 3) uint8 image, computed independently of the processor."""
    return (torch.from_numpy(image).permute(2, 0, 1).double() / 255 - MEAN) / STD


@pytest.fixture(scope="module")
def processor() -> ViTAStereoImageProcessor:
    return ViTAStereoImageProcessor()


@pytest.mark.parametrize("multiple", [64, 8, 1])
@pytest.mark.parametrize("size", [(1, 1), (2, 3), (5, 7), (63, 64), (64, 64), (65, 129), (100, 37)])
def test_pad_and_crop_round_trip_exactly(size, multiple):
    height, width = size
    left, right = random_image(height, width, seed=1), random_image(height, width, seed=2)
    inputs = ViTAStereoImageProcessor(pad_multiple=multiple)(left, right)

    padded_height, padded_width = inputs["pixel_values_left"].shape[-2:]
    assert (padded_height, padded_width) == (
        math.ceil(height / multiple) * multiple,
        math.ceil(width / multiple) * multiple,
    )
    for pixel_values, image in ((inputs["pixel_values_left"], left), (inputs["pixel_values_right"], right)):
        assert pixel_values.dtype == torch.float32 and pixel_values.shape[:2] == (1, 3)
        torch.testing.assert_close(pixel_values[0, :, :height, :width].double(), normalised(image), atol=1e-6, rtol=0)
        padding = pixel_values.clone()
        padding[..., :height, :width] = 0
        assert not padding.any()
    assert inputs["original_sizes"].tolist() == [[height, width]] == inputs["resized_sizes"].tolist()

    disparity = torch.rand(1, padded_height, padded_width) * 50
    restored = ViTAStereoImageProcessor().post_process_disparity(
        disparity, inputs["original_sizes"], inputs["resized_sizes"]
    )
    assert len(restored) == 1
    assert torch.equal(restored[0]["predicted_disparity"], disparity[0, :height, :width])


@pytest.mark.parametrize(
    "options, size, resized",
    [
        ({"resize_scale": 0.5}, (32, 64), (16, 32)),
        ({"resize_scale": 2.0}, (10, 30), (20, 60)),
        ({"resize_scale": 0.75}, (30, 50), (22, 38)),
        ({"max_size": 64}, (40, 128), (20, 64)),
        ({"max_size": 64}, (30, 20), (30, 20)),
    ],
)
def test_resize_then_undo_scales_disparity_values(processor, options, size, resized):
    image = random_image(*size)
    inputs = processor(image, image, **options)
    assert inputs["original_sizes"].tolist() == [list(size)]
    assert inputs["resized_sizes"].tolist() == [list(resized)]
    padded = inputs["pixel_values_left"]
    assert padded[..., resized[0] :, :].abs().sum() == 0 and padded[..., resized[1] :].abs().sum() == 0

    # A disparity of 7 px at the resized width is 7 * W / w px at the original width, everywhere.
    disparity = torch.full((1, *padded.shape[-2:]), 7.0)
    for resample in ("bilinear", "nearest"):
        (result,) = processor.post_process_disparity(
            disparity, target_sizes=inputs["original_sizes"], resized_sizes=inputs["resized_sizes"], resample=resample
        )
        assert result["predicted_disparity"].shape == size
        torch.testing.assert_close(result["predicted_disparity"], torch.full(size, 7.0 * size[1] / resized[1]))


def test_nearest_undo_keeps_predicted_values(processor):
    disparity = torch.zeros(1, 64, 64)
    disparity[0, :8, :16] = torch.arange(8 * 16, dtype=torch.float32).reshape(8, 16)
    (result,) = processor.post_process_disparity(disparity, [[16, 32]], [[8, 16]], resample="nearest")
    expected = disparity[0, :8, :16].repeat_interleave(2, 0).repeat_interleave(2, 1) * 2
    assert torch.equal(result["predicted_disparity"], expected)


def test_resize_is_bilinear_on_both_views(processor):
    left, right = random_image(32, 64, seed=3), random_image(32, 64, seed=4)
    inputs = processor(left, right, resize_scale=0.5)
    for pixel_values, image in ((inputs["pixel_values_left"], left), (inputs["pixel_values_right"], right)):
        source = torch.from_numpy(image).permute(2, 0, 1)[None].double() / 255
        expected = torch.nn.functional.interpolate(source, size=(16, 32), mode="bilinear", antialias=True)
        torch.testing.assert_close(
            pixel_values[0, :, :16, :32].double(), ((expected[0] - MEAN) / STD), atol=1e-5, rtol=0
        )


def test_grayscale_inputs_repeat_to_three_channels(processor):
    gray = random_image(9, 13, channels=0)
    rgb = np.repeat(gray[:, :, None], 3, axis=2)
    expected = processor(rgb, rgb)["pixel_values_left"]
    for view in (
        gray,
        gray[:, :, None],
        PIL.Image.fromarray(gray),
        torch.from_numpy(gray),
        torch.from_numpy(gray)[None],
    ):
        assert torch.equal(processor(view, view)["pixel_values_left"], expected)


def test_rgba_inputs_drop_alpha(processor):
    rgb = random_image(9, 13)
    rgba = np.concatenate([rgb, random_image(9, 13, channels=1, seed=5)], axis=2)
    expected = processor(rgb, rgb)["pixel_values_left"]
    for view in (rgba, PIL.Image.fromarray(rgba, mode="RGBA"), torch.from_numpy(rgba).permute(2, 0, 1)):
        assert torch.equal(processor(view, view)["pixel_values_left"], expected)


def test_channel_order_is_rgb(processor):
    red = np.zeros((4, 4, 3), dtype=np.uint8)
    red[..., 0] = 255
    pixel_values = processor(PIL.Image.fromarray(red), red)["pixel_values_left"][0, :, :4, :4]
    torch.testing.assert_close(pixel_values[:, 0, 0], (torch.tensor([1.0, 0.0, 0.0]) - MEAN.flatten()) / STD.flatten())


def test_float_inputs_match_uint8_exactly(processor):
    image = np.tile(np.arange(256, dtype=np.uint8).reshape(16, 16, 1), (1, 1, 3))
    expected = processor(image, image)["pixel_values_left"]
    views = [
        image.astype(np.float32) / 255,
        image / 255.0,
        torch.from_numpy(image).permute(2, 0, 1),
        torch.from_numpy(image).permute(2, 0, 1).float() / 255,
        PIL.Image.fromarray(image),
    ]
    for view in views:
        assert torch.equal(processor(view, view)["pixel_values_left"], expected)


def test_16_bit_inputs_scale_by_65535(processor):
    image = random_image(6, 6)
    deep = image.astype(np.uint16) * 257
    assert torch.equal(processor(deep, deep)["pixel_values_left"], processor(image, image)["pixel_values_left"])
    gray = PIL.Image.fromarray(deep[:, :, 0])
    assert gray.mode.startswith("I;16")
    expected = processor(image[:, :, 0], image[:, :, 0])["pixel_values_left"]
    assert torch.equal(processor(gray, gray)["pixel_values_left"], expected)


def test_batch_of_pairs_of_different_sizes(processor):
    sizes = [(20, 70), (64, 30), (5, 5)]
    lefts = [random_image(*size, seed=index) for index, size in enumerate(sizes)]
    rights = [random_image(*size, seed=10 + index) for index, size in enumerate(sizes)]
    inputs = processor(lefts, rights)

    assert inputs["pixel_values_left"].shape == (3, 3, 64, 128)
    assert inputs["original_sizes"].tolist() == [list(size) for size in sizes]
    for index, (height, width) in enumerate(sizes):
        alone = processor(lefts[index], rights[index])
        for key in ("pixel_values_left", "pixel_values_right"):
            assert torch.equal(inputs[key][index, :, :height, :width], alone[key][0, :, :height, :width])
            assert inputs[key][index, :, height:].abs().sum() == 0 and inputs[key][index, ..., width:].abs().sum() == 0

    disparity = torch.rand(3, 64, 128)
    results = processor.post_process_disparity(disparity, inputs["original_sizes"], inputs["resized_sizes"])
    for result, (height, width), full in zip(results, sizes, disparity, strict=True):
        assert torch.equal(result["predicted_disparity"], full[:height, :width])


def test_batched_tensors_are_split_into_pairs(processor):
    batch = torch.rand(2, 3, 10, 12)
    inputs = processor(batch, batch)
    assert inputs["pixel_values_left"].shape == (2, 3, 64, 64)
    assert torch.equal(inputs["pixel_values_left"][1], processor(batch[1], batch[1])["pixel_values_left"][0])


def test_post_process_accepts_a_channel_dimension(processor):
    disparity = torch.rand(1, 1, 64, 64)
    (result,) = processor.post_process_disparity(disparity, [(10, 20)])
    assert torch.equal(result["predicted_disparity"], disparity[0, 0, :10, :20])


@pytest.mark.parametrize(
    "left, right, message",
    [
        (random_image(10, 20), random_image(10, 21), r"left image is 10x20 \(HxW\) but the right image is 10x21"),
        ([random_image(4, 4)] * 2, [random_image(4, 4)], "Got 2 left images but 1 right images"),
        ([], [], "Got no images"),
        ("left.png", "right.png", "expected an image or a list of images, got str"),
        (["left.png"], ["right.png"], "expected a PIL image, numpy array or torch tensor, got str"),
        (3, 4, "expected an image or a list of images, got int"),
        (random_image(4, 4, channels=2), random_image(4, 4, channels=2), "expected 1, 3 or 4 channels.*got 2"),
        (np.zeros((1, 1, 4, 4, 3)), np.zeros((1, 1, 4, 4, 3)), r"must have shape \(H, W\) or \(H, W, C\)"),
        (torch.zeros(4), torch.zeros(4), r"must have shape \(H, W\) or \(C, H, W\), got \(4,\)"),
        (np.full((4, 4, 3), 2.0), np.full((4, 4, 3), 2.0), r"float images must have values in \[0, 1\], got \[2, 2\]"),
        (np.zeros((4, 4), dtype=np.int32), np.zeros((4, 4), dtype=np.int32), "unsupported pixel type torch.int32"),
        (np.zeros((0, 4, 3), dtype=np.uint8), np.zeros((0, 4, 3), dtype=np.uint8), "the image is empty"),
    ],
)
def test_bad_inputs_raise_value_errors(processor, left, right, message):
    with pytest.raises(ValueError, match=message):
        processor(left, right)


def test_mismatched_pair_in_a_batch_is_named(processor):
    with pytest.raises(ValueError, match="pair 1: the left image is 8x8"):
        processor([random_image(8, 8)] * 2, [random_image(8, 8), random_image(8, 9)])


def test_bad_options_raise(processor):
    image = random_image(4, 4)
    with pytest.raises(ValueError, match="resize_scale .* or max_size .*, not both"):
        processor(image, image, resize_scale=0.5, max_size=10)
    with pytest.raises(ValueError, match="resize_scale must be positive"):
        ViTAStereoImageProcessor(resize_scale=0.0)
    with pytest.raises(ValueError, match="pad_multiple must be a positive integer"):
        processor(image, image, pad_multiple=0)
    with pytest.raises(TypeError, match="size"):
        processor(image, image, size=32)


def test_post_process_errors(processor):
    with pytest.raises(ValueError, match="target_sizes has 2 sizes for a batch of 1"):
        processor.post_process_disparity(torch.zeros(1, 64, 64), [(4, 4), (4, 4)])
    with pytest.raises(ValueError, match="does not fit a disparity map of 64x64"):
        processor.post_process_disparity(torch.zeros(1, 64, 64), [(65, 4)])
    with pytest.raises(ValueError, match="resample must be one of"):
        processor.post_process_disparity(torch.zeros(1, 64, 64), [(4, 4)], resample="bicubic")


def test_save_and_load_through_auto_image_processor(tmp_path):
    ViTAStereoImageProcessor(max_size=640, pad_multiple=32).save_pretrained(tmp_path)
    assert (tmp_path / "preprocessor_config.json").is_file()
    loaded = AutoImageProcessor.from_pretrained(tmp_path)
    assert type(loaded) is ViTAStereoImageProcessor
    assert (loaded.max_size, loaded.pad_multiple, loaded.resize_scale) == (640, 32, None)
    assert loaded.image_mean == (0.485, 0.456, 0.406)


@pytest.mark.parametrize(
    "return_tensors, array_type", [("pt", torch.Tensor), (None, torch.Tensor), ("np", np.ndarray)]
)
def test_return_tensors(processor, return_tensors, array_type):
    image = random_image(10, 20)
    inputs = processor(image, image, return_tensors=return_tensors)
    assert all(isinstance(inputs[key], array_type) for key in inputs)
    np.testing.assert_array_equal(
        np.asarray(inputs["pixel_values_left"]), processor(image, image)["pixel_values_left"]
    )


def test_switches_turn_steps_off(processor):
    image = random_image(40, 100)
    scaled = torch.from_numpy(image).permute(2, 0, 1).double() / 255
    unnormalised = processor(image, image, do_normalize=False)["pixel_values_left"]
    torch.testing.assert_close(unnormalised[0, :, :40, :100].double(), scaled, atol=1e-7, rtol=0)
    unpadded = processor(image, image, do_pad=False)
    assert unpadded["pixel_values_left"].shape == (1, 3, 40, 100)
    assert torch.equal(unpadded["pixel_values_left"], processor(image, image)["pixel_values_left"][..., :40, :100])
    assert processor(image, image, max_size=64, do_resize=False)["resized_sizes"].tolist() == [[40, 100]]
    with pytest.raises(ValueError, match="Pairs of different sizes .* need do_pad=True"):
        processor([image, image[:20]], [image, image[:20]], do_pad=False)


def test_rescale_factor_takes_floats_in_0_255_like_uint8(processor):
    image = random_image(9, 13)
    expected = processor(image, image)["pixel_values_left"]
    as_float = image.astype(np.float32)
    assert torch.equal(processor(as_float, as_float, rescale_factor=1 / 255)["pixel_values_left"], expected)
    with pytest.raises(ValueError, match=r"rescale_factor=1 must have values in \[0, 1\], got \[0, 2"):
        processor(as_float, as_float, rescale_factor=1.0)


def test_pad_is_the_padding_of_preprocess(processor):
    sizes = [(20, 70), (64, 30)]
    lefts = [random_image(*size, seed=index) for index, size in enumerate(sizes)]
    rights = [random_image(*size, seed=5 + index) for index, size in enumerate(sizes)]
    expected = processor(lefts, rights)
    unpadded = [processor(left, right, do_pad=False) for left, right in zip(lefts, rights, strict=True)]
    labels = [torch.rand(size) for size in sizes]
    padded = processor.pad(
        [inputs["pixel_values_left"][0] for inputs in unpadded],
        [inputs["pixel_values_right"][0] for inputs in unpadded],
        labels=labels,
    )
    for key in ("pixel_values_left", "pixel_values_right", "resized_sizes"):
        assert torch.equal(padded[key], expected[key])
    assert padded["labels"].shape == (2, 64, 128)
    for index, (height, width) in enumerate(sizes):
        assert torch.equal(padded["labels"][index, :height, :width], labels[index])
        assert not padded["labels"][index, height:].any() and not padded["labels"][index, :, width:].any()
    cropped = processor.post_process_disparity(padded["labels"], resized_sizes=padded["resized_sizes"])
    assert all(
        torch.equal(result["predicted_disparity"], label) for result, label in zip(cropped, labels, strict=True)
    )
    with pytest.raises(ValueError, match="labels has sizes"):
        processor.pad(padded["pixel_values_left"], padded["pixel_values_right"], labels=[labels[1], labels[0]])


def test_post_process_without_sizes_returns_the_maps_whole(processor):
    disparity = torch.rand(2, 64, 64)
    results = processor.post_process_disparity(disparity)
    assert all(
        torch.equal(result["predicted_disparity"], full) for result, full in zip(results, disparity, strict=True)
    )


def test_a_resize_scale_that_leaves_too_few_patches_is_warned(processor, caplog):
    image = np.zeros((300, 400, 3), dtype=np.uint8)
    with caplog.at_level("WARNING"):
        processor(image, image, resize_scale=0.9)
        assert "resize_scale" not in caplog.text
        processor(image, image, resize_scale=0.25)
    assert "resize_scale=0.25 shrinks a 300x400 pair to 75x100, fewer than 16 backbone patches" in caplog.text
