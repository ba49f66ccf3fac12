"""The stereo-matching pipeline end to end on a tiny random-init model, plus depth and colourisation."""

from __future__ import annotations

import cv2
import numpy as np
import PIL.Image
import pytest
import torch
from transformers import AutoConfig, AutoImageProcessor, AutoModel, BertConfig, BertModel, pipeline

from tests.helpers import tiny_model
from tests.helpers.dataset_writers import write_image
from vitas_hf import (
    StereoMatchingPipeline,
    ViTAStereoConfig,
    ViTAStereoImageProcessor,
    colorize_disparity,
    hardware,
)
from vitas_hf.data import ImageFileError
from vitas_hf.visualization import COLORMAPS

SIZE = (40, 90)  # not a multiple of 64: exercises padding and cropping


def random_view(height: int, width: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory, model):
    path = tmp_path_factory.mktemp("tiny_vitastereo")
    model.save_pretrained(path)
    ViTAStereoImageProcessor(pad_multiple=model.config.padding_multiple).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def stereo(model):
    return StereoMatchingPipeline(model=model, image_processor=ViTAStereoImageProcessor(), device="cpu")


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    left, right = random_view(*SIZE, seed=1), random_view(*SIZE, seed=2)
    return write_image(folder / "left.png", left), write_image(folder / "right.png", right), left, right


def expected_disparity(model, lefts, rights, dtype: torch.dtype, **options) -> list[torch.Tensor]:
    """The model + processor path, written out by hand, computing in `dtype` as the pipeline does (autocast and the
    weight layout it picks for that dtype)."""
    processor = ViTAStereoImageProcessor()
    inputs = processor(lefts, rights, **options)
    model.to_fastest_layout(dtype)
    with torch.no_grad(), torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
        outputs = model(inputs["pixel_values_left"], inputs["pixel_values_right"])
    results = processor.post_process_disparity(outputs, inputs["original_sizes"], inputs["resized_sizes"])
    return [result["predicted_disparity"] for result in results]


def test_pipeline_factory_loads_the_task_from_a_folder(model_dir, pair_files):
    stereo = pipeline("stereo-matching", model=str(model_dir), device="cpu")
    assert isinstance(stereo, StereoMatchingPipeline)
    assert isinstance(stereo.image_processor, ViTAStereoImageProcessor)
    result = stereo(pair_files[:2])
    assert set(result) == {"predicted_disparity", "confidence", "disparity", "working_disparity"}
    assert result["predicted_disparity"].shape == SIZE and result["predicted_disparity"].dtype == torch.float32
    assert result["disparity"].mode == "RGB" and result["disparity"].size == SIZE[::-1]


def test_pipeline_matches_model_and_processor(stereo, model, pair_files, auto_dtype):
    left_path, right_path, left, right = pair_files
    (expected,) = expected_disparity(model, left, right, auto_dtype)
    assert torch.equal(stereo((left_path, right_path))["predicted_disparity"], expected)
    assert torch.equal(stereo(left, right)["predicted_disparity"], expected)
    assert torch.equal(stereo((PIL.Image.fromarray(left), str(right_path)))["predicted_disparity"], expected)


def test_batches_of_pairs_of_different_sizes_keep_order_and_sizes(stereo, model, auto_dtype):
    sizes = [(40, 90), (20, 30), (64, 64)]
    lefts = [random_view(*size, seed=index) for index, size in enumerate(sizes)]
    rights = [random_view(*size, seed=10 + index) for index, size in enumerate(sizes)]
    results = stereo(list(zip(lefts, rights, strict=True)), batch_size=2)
    assert [tuple(result["predicted_disparity"].shape) for result in results] == sizes
    expected = expected_disparity(model, lefts[:2], rights[:2], auto_dtype)
    expected += expected_disparity(model, lefts[2:], rights[2:], auto_dtype)
    for result, disparity in zip(results, expected, strict=True):
        assert torch.equal(result["predicted_disparity"], disparity)
    assert len(stereo(lefts, rights)) == 3


def test_stacked_views_are_a_batch_of_pairs(stereo, model, auto_dtype):
    lefts, rights = torch.rand(2, 3, 20, 30), torch.rand(2, 3, 20, 30)
    results = stereo(lefts, rights)
    assert len(results) == 2
    for result, left, right in zip(results, lefts, rights, strict=True):
        assert torch.equal(result["predicted_disparity"], expected_disparity(model, left, right, auto_dtype)[0])


def test_resize_returns_the_original_size(stereo, model, pair_files, auto_dtype):
    _, _, left, right = pair_files
    result = stereo((left, right), max_size=64)
    (expected,) = expected_disparity(model, left, right, auto_dtype, max_size=64)
    assert result["predicted_disparity"].shape == SIZE
    assert torch.equal(result["predicted_disparity"], expected)


def test_depth_from_focal_length_and_baseline(stereo, pair_files):
    result = stereo(pair_files[:2], focal_length=500.0, baseline=0.2)
    disparity, depth = result["predicted_disparity"], result["depth"]
    assert depth.shape == SIZE and torch.isfinite(depth).all()
    positive = disparity > 0
    torch.testing.assert_close(depth[positive], 100.0 / disparity[positive])
    assert (depth[~positive] == 0).all()


def test_num_iterations_dtype_and_layout_reach_the_model(stereo, native_bfloat16):
    seen = {}
    convolution = next(m for m in stereo.model.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3))

    def record_call(module, args, kwargs):
        seen["num_iterations"] = kwargs.get("num_iterations")

    def record_dtype(module, args, output):
        seen["dtype"] = output.dtype

    first_layer = next(m for m in stereo.model.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.Linear))
    hooks = [
        stereo.model.register_forward_pre_hook(record_call, with_kwargs=True),
        first_layer.register_forward_hook(record_dtype),
    ]
    try:
        view = random_view(16, 16, seed=3)
        result = stereo((view, view), num_iterations=1, dtype="bfloat16")
        assert seen == {"num_iterations": 1, "dtype": torch.bfloat16}
        assert result["predicted_disparity"].dtype == torch.float32
        # the layout `hardware.prefers_channels_last` picks for this class (channels-last for bfloat16 with AMX)
        channels_last = hardware.prefers_channels_last("cpu", torch.bfloat16)
        assert not convolution.weight.is_inference()
        assert convolution.weight.is_contiguous() != channels_last
        assert convolution.weight.is_contiguous(memory_format=torch.channels_last) == channels_last
        stereo((view, view))  # dtype "auto": bfloat16 where the CPU computes it natively, else float32
        auto = torch.bfloat16 if hardware.native_bfloat16("cpu") else torch.float32
        assert seen == {"num_iterations": None, "dtype": auto}
        assert convolution.weight.is_contiguous() != hardware.prefers_channels_last("cpu", auto)
    finally:
        for hook in hooks:
            hook.remove()


def test_pipeline_without_a_saved_processor_uses_the_model_padding(model):
    stereo = StereoMatchingPipeline(model=model, device="cpu")
    assert stereo.image_processor.pad_multiple == model.config.padding_multiple


def test_unreadable_file_names_the_path(stereo, tmp_path, pair_files):
    with pytest.raises(ImageFileError, match="missing.png"):
        stereo((pair_files[0], tmp_path / "missing.png"))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda stereo, view: stereo([]), "Got no stereo pairs"),
        (lambda stereo, view: stereo(view), "Expected a \\(left, right\\) pair or a list of pairs, got ndarray"),
        (lambda stereo, view: stereo([(view, view), (view,)]), "Pair 1 is not a \\(left, right\\) pair"),
        (lambda stereo, view: stereo([view, view], [view]), "Got 2 left images but 1 right images"),
        (lambda stereo, view: stereo((view, view), focal_length=500.0), "needs both focal_length"),
        (lambda stereo, view: stereo((view, view), focal_length=5.0, baseline=-1.0), "must be positive"),
        (lambda stereo, view: stereo((view, view), dtype="int8"), "dtype must be one of"),
    ],
)
def test_bad_pipeline_inputs(stereo, call, message):
    with pytest.raises(ValueError, match=message):
        call(stereo, random_view(8, 8, seed=0))


def test_colorize_disparity_scale_and_invalid_pixels():
    disparity = np.array([[0.0, 10.0, 20.0, 40.0, np.nan, -1.0]], dtype=np.float32)
    picture = np.asarray(colorize_disparity(disparity, max_disparity=20.0, colormap="turbo"))
    assert picture.shape == (1, 6, 3) and picture.dtype == np.uint8
    scale = cv2.cvtColor(
        cv2.applyColorMap(np.array([[128, 255]], dtype=np.uint8), COLORMAPS["turbo"]), cv2.COLOR_BGR2RGB
    )
    np.testing.assert_array_equal(picture[0, 1], scale[0, 0])  # 10 / 20 of the scale
    np.testing.assert_array_equal(picture[0, 2], scale[0, 1])  # the top of the scale
    np.testing.assert_array_equal(picture[0, 3], scale[0, 1])  # above the top: clipped
    assert not picture[0, [0, 4, 5]].any()  # zero, NaN and negative disparity are black


def test_colorize_disparity_defaults_to_the_99th_percentile():
    disparity = torch.linspace(1, 100, 100).reshape(10, 10)
    percentile = float(np.percentile(disparity.numpy(), 99))
    assert colorize_disparity(disparity) == colorize_disparity(disparity.numpy(), max_disparity=percentile)
    assert colorize_disparity(disparity) != colorize_disparity(disparity, max_disparity=100.0)
    assert not np.asarray(colorize_disparity(np.zeros((3, 4)))).any()


def test_colorize_disparity_errors():
    with pytest.raises(ValueError, match="Unknown colormap 'rainbow'"):
        colorize_disparity(np.ones((2, 2)), colormap="rainbow")
    with pytest.raises(ValueError, match=r"\(H, W\) disparity map, got shape \(1, 2, 2\)"):
        colorize_disparity(np.ones((1, 2, 2)))
    with pytest.raises(ValueError, match="max_disparity must be positive"):
        colorize_disparity(np.ones((2, 2)), max_disparity=0.0)


def test_a_model_of_another_type_is_refused_by_name(tmp_path):
    BertModel(BertConfig(vocab_size=8, hidden_size=8, num_hidden_layers=1, num_attention_heads=2)).save_pretrained(
        tmp_path
    )
    with pytest.raises(ValueError, match="needs a ViTAStereo model .*got a BertModel \\(model_type 'bert'\\)"):
        pipeline("stereo-matching", model=str(tmp_path), device="cpu")


def test_max_size_below_the_padding_is_refused_and_a_small_one_warned(stereo, pair_files, caplog):
    pair = pair_files[:2]
    with pytest.raises(ValueError, match="max_size=10 is below pad_multiple=64"):
        stereo(pair, max_size=10)
    with caplog.at_level("WARNING"):
        stereo(pair, max_size=80, num_iterations=1)
    assert "max_size=80 leaves the backbone fewer than 16 patches along the longer side" in caplog.text


def test_auto_classes_from_one_folder_in_the_transformers_idiom(model_dir, stereo, pair_files):
    """`processor(l, r, return_tensors="pt")`, `model(**inputs)`, `post_process_disparity(outputs, target_sizes=...)`."""
    _, _, left, right = pair_files
    processor = AutoImageProcessor.from_pretrained(model_dir)
    model = AutoModel.from_pretrained(model_dir).eval()
    assert isinstance(processor, ViTAStereoImageProcessor) and isinstance(
        AutoConfig.from_pretrained(model_dir), ViTAStereoConfig
    )
    inputs = processor(left, right, return_tensors="pt")
    model.to_fastest_layout(torch.float32)  # the pipeline's weight layout, which float32 rounds by on some CPUs
    with torch.no_grad():
        outputs = model(**inputs)
    (result,) = processor.post_process_disparity(
        outputs, target_sizes=inputs["original_sizes"], resized_sizes=inputs["resized_sizes"]
    )
    # the idiom computes in the model's float32; the pipeline's default "auto" is bfloat16 on some machines
    assert torch.equal(result["predicted_disparity"], stereo((left, right), dtype="float32")["predicted_disparity"])
    with torch.no_grad():
        as_tuple = model(**inputs, return_dict=False)
    assert isinstance(as_tuple, tuple) and torch.equal(as_tuple[0], outputs.predicted_disparity)


@pytest.mark.slow  # float16 on the CPU is PyTorch's emulation
def test_a_float16_pass_that_overflows_is_warned_about(caplog):
    """The shipped model's context features exceed float16's 65,504 (NaN at 80% of a Motorcycle crop's pixels): a
    float16 pass whose disparity is not finite says so and names the dtypes that hold it."""
    model = tiny_model()
    with torch.no_grad():
        model.backend.update_block.disp_head.conv2.bias.fill_(float("inf"))  # stands in for the overflow
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (64, 128, 3), dtype=np.uint8) for _ in range(2))
    with caplog.at_level("WARNING"):
        StereoMatchingPipeline(model=model, device="cpu")((left, right), num_iterations=1, dtype="float16")
    assert "the float16 disparity is not finite at 100% of the pixels" in caplog.text
    assert "use dtype='bfloat16'" in caplog.text
