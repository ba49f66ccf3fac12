"""`vitas-hf predict` end to end on a tiny random-init model: pairing, outputs, overwrite protection, failures."""

from __future__ import annotations

import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from transformers import BertConfig, BertModel

from tests.helpers.dataset_writers import write_image
from vitas_hf import StereoMatchingPipeline, ViTAStereoConfig, hardware
from vitas_hf.cli import main
from vitas_hf.data import read_image, read_kitti_disparity, read_pfm

HEIGHT, WIDTH = 32, 48
DISPARITY_SUFFIXES = ("_color.png", "_disp.png", "_disp.pfm")


def write_view(path: Path, seed: int, size: tuple[int, int] = (HEIGHT, WIDTH)) -> Path:
    return write_image(path, np.random.default_rng(seed).integers(0, 256, (*size, 3), dtype=np.uint8))


def written(folder: Path) -> list[str]:
    return sorted(path.name for path in folder.iterdir())


@pytest.fixture
def pair(tmp_path) -> tuple[Path, Path]:
    return write_view(tmp_path / "in" / "scene_L.png", 1), write_view(tmp_path / "in" / "scene_R.png", 2)


def predict(model_dir: Path, *flags: str | Path) -> int:
    return main(["predict", "--model", str(model_dir), *map(str, flags)])


def test_single_pair_writes_all_formats_at_the_input_size(model, model_dir, pair, tmp_path, capsys):
    output = tmp_path / "out"
    assert predict(model_dir, "--left", pair[0], "--right", pair[1], "--output", output, "--save-npy") == 0
    assert written(output) == ["scene_L_color.png", "scene_L_disp.npy", "scene_L_disp.pfm", "scene_L_disp.png"]
    assert "1 written, 0 failed" in capsys.readouterr().out

    expected = StereoMatchingPipeline(model=model, device="cpu")(pair)["predicted_disparity"].numpy()
    disparity = read_pfm(output / "scene_L_disp.pfm")
    np.testing.assert_array_equal(disparity, expected)
    np.testing.assert_array_equal(np.load(output / "scene_L_disp.npy"), expected)
    kitti, valid = read_kitti_disparity(output / "scene_L_disp.png")
    np.testing.assert_array_equal(valid, expected > 1 / 512)
    assert np.abs(kitti[valid] - expected[valid]).max() <= 1 / 512
    assert read_image(output / "scene_L_color.png").shape == (HEIGHT, WIDTH, 3)


def test_coarse_to_fine_writes_the_pipelines_coarse_to_fine_answer(model, model_dir, pair, tmp_path):
    output = tmp_path / "out"
    flags = ("--left", pair[0], "--right", pair[1], "--output", output, "--coarse-to-fine", "0.5")
    assert predict(model_dir, *flags, "--num-iterations", "2") == 0
    stereo = StereoMatchingPipeline(model=model, device="cpu")
    expected = stereo(pair, coarse_to_fine=0.5, num_iterations=2)["predicted_disparity"].numpy()
    np.testing.assert_array_equal(read_pfm(output / "scene_L_disp.pfm"), expected)
    assert not np.array_equal(expected, stereo(pair, num_iterations=2)["predicted_disparity"].numpy())


def test_depth_is_written_with_focal_length_and_baseline(model_dir, pair, tmp_path):
    output = tmp_path / "out"
    flags = ("--left", pair[0], "--right", pair[1], "--output", output, "--focal-length", 200, "--baseline", 0.5)
    assert predict(model_dir, *flags) == 0
    disparity, depth = read_pfm(output / "scene_L_disp.pfm"), read_pfm(output / "scene_L_depth.pfm")
    positive = disparity > 0
    np.testing.assert_allclose(depth[positive], 100.0 / disparity[positive], rtol=1e-6)
    assert np.isfinite(depth).all() and (depth[~positive] == 0).all()


def test_existing_outputs_are_not_overwritten(model_dir, pair, tmp_path, capsys):
    output = tmp_path / "out"
    flags = ("--left", pair[0], "--right", pair[1], "--output", output)
    assert predict(model_dir, *flags) == 0
    (output / "scene_L_disp.pfm").write_bytes(b"mine")
    capsys.readouterr()

    assert predict(model_dir, *flags) == 2
    error = capsys.readouterr().err
    assert "refusing to overwrite" in error and "scene_L_disp.pfm" in error and "scene_L_color.png" in error
    assert (output / "scene_L_disp.pfm").read_bytes() == b"mine"

    assert predict(model_dir, *flags, "--overwrite") == 0
    assert read_pfm(output / "scene_L_disp.pfm").shape == (HEIGHT, WIDTH)


def test_input_images_are_never_overwritten(model_dir, tmp_path, capsys):
    left, right = write_view(tmp_path / "a.png", 0), write_view(tmp_path / "a_disp.png", 1)
    original = right.read_bytes()
    assert predict(model_dir, "--left", left, "--right", right, "--output", tmp_path, "--overwrite") == 2
    assert "outputs would replace input images" in capsys.readouterr().err
    assert right.read_bytes() == original


def test_kitti_layout_with_a_corrupt_image_reports_it_and_writes_the_rest(model_dir, tmp_path, capsys):
    for index in range(3):
        write_view(tmp_path / "kitti" / "image_2" / f"00000{index}_10.png", index)
        write_view(tmp_path / "kitti" / "image_3" / f"00000{index}_10.png", 10 + index)
    (tmp_path / "kitti" / "image_3" / "000001_10.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    output = tmp_path / "out"

    assert predict(model_dir, "--input", tmp_path / "kitti", "--output", output, "--batch-size", 2) == 1
    captured = capsys.readouterr()
    assert "failed 000001_10" in captured.err and "image_3/000001_10.png" in captured.err
    assert "2 written, 1 failed" in captured.out
    names = ("000000_10", "000002_10")
    assert written(output) == sorted(name + suffix for name in names for suffix in DISPARITY_SUFFIXES)


def test_kitti_2012_layout_and_pairs_of_different_sizes_in_one_batch(model_dir, tmp_path):
    write_view(tmp_path / "kitti12" / "colored_0" / "a.png", 0, size=(20, 30))
    write_view(tmp_path / "kitti12" / "colored_1" / "a.png", 1, size=(20, 30))
    write_view(tmp_path / "kitti12" / "colored_0" / "b.png", 2, size=(40, 70))
    write_view(tmp_path / "kitti12" / "colored_1" / "b.png", 3, size=(40, 70))
    output = tmp_path / "out"
    assert predict(model_dir, "--input", tmp_path / "kitti12", "--output", output, "--batch-size", 2) == 0
    assert read_pfm(output / "a_disp.pfm").shape == (20, 30)
    assert read_pfm(output / "b_disp.pfm").shape == (40, 70)


def test_middlebury_scenes_are_named_by_folder(model_dir, tmp_path):
    for index, scene in enumerate(("Adirondack", "Motorcycle")):
        write_view(tmp_path / "mb" / scene / "im0.png", index)
        write_view(tmp_path / "mb" / scene / "im1.png", 10 + index)
    output = tmp_path / "out"
    assert predict(model_dir, "--input", tmp_path / "mb", "--output", output, "--max-size", 64) == 0
    assert written(output) == sorted(
        scene + suffix for scene in ("Adirondack", "Motorcycle") for suffix in DISPARITY_SUFFIXES
    )
    assert read_pfm(output / "Motorcycle_disp.pfm").shape == (HEIGHT, WIDTH)


def test_folders_pair_by_name_and_globs_in_sorted_order(model_dir, tmp_path):
    for index, name in enumerate(("x.png", "y.png")):
        write_view(tmp_path / "left" / name, index)
        write_view(tmp_path / "right" / name, 10 + index)
    assert (
        predict(model_dir, "--left", tmp_path / "left", "--right", tmp_path / "right", "--output", tmp_path / "a") == 0
    )
    assert written(tmp_path / "a") == sorted(name + suffix for name in "xy" for suffix in DISPARITY_SUFFIXES)

    flags = (
        "--left",
        tmp_path / "left" / "*.png",
        "--right",
        tmp_path / "right" / "*.png",
        "--output",
        tmp_path / "b",
    )
    assert predict(model_dir, *flags) == 0
    assert written(tmp_path / "b") == written(tmp_path / "a")


def test_globs_with_repeated_file_names_get_distinct_names(model_dir, tmp_path):
    for scene in ("one", "two"):
        write_view(tmp_path / scene / "left.png", 0)
        write_view(tmp_path / scene / "right.png", 1)
    flags = (
        "--left",
        tmp_path / "*" / "left.png",
        "--right",
        tmp_path / "*" / "right.png",
        "--output",
        tmp_path / "out",
    )
    assert predict(model_dir, *flags) == 0
    assert {"one_left_disp.pfm", "two_left_disp.pfm"} <= set(written(tmp_path / "out"))


@pytest.mark.parametrize(
    "flags, message",
    [
        (("--left", "{left}"), "Give --left and --right, or --input"),
        (("--input", "{root}", "--left", "{left}", "--right", "{right}"), "not both"),
        (("--input", "{root}"), "No known stereo layout in"),
        (("--left", "{root}/in", "--right", "{root}/missing"), "missing does not exist"),
        (("--left", "{root}/in", "--right", "{left}"), "must both be files, both folders or both globs"),
        (("--left", "{root}/in/*_L.png", "--right", "{root}/in/*.png"), "matches 1 files but .* matches 2"),
        (
            ("--left", "{left}", "--right", "{right}", "--focal-length", "100"),
            "needs both --focal-length and --baseline",
        ),
        (("--left", "{left}", "--right", "{right}", "--batch-size", "0"), "--batch-size: must be positive, got 0"),
        (("--left", "{left}", "--right", "{right}", "--device", "foo"), "--device 'foo' is not a torch device"),
        (("--left", "{left}", "--right", "{right}", "--device", "cuda:99"), "no cuda device|has \\d+ cuda device"),
        (("--left", "{left}", "--right", "{right}", "--max-size", "10"), "max_size=10 is below pad_multiple=64"),
        (("--left", "{left}", "--right", "{right}", "--num-iterations", "some"), "--num-iterations: must be a positive whole number or auto, got some"),
        (
            ("--left", "{left}", "--right", "{right}", "--tolerance", "0.2"),
            "--tolerance goes with --num-iterations auto",
        ),
        (
            ("--left", "{left}", "--right", "{right}", "--num-iterations", "auto", "--tolerance", "0"),
            "--tolerance: must be positive",
        ),
        (("--left", "{left}", "--right", "{right}", "--coarse-to-fine", "1.5"), "--coarse-to-fine must be a scale below 1"),
        (
            ("--left", "{left}", "--right", "{right}", "--coarse-to-fine", "0.5", "--lr-check", "1"),
            "--coarse-to-fine does not go with --lr-check",
        ),
        (
            ("--left", "{left}", "--right", "{right}", "--coarse-to-fine", "0.5", "--max-size", "640"),
            "argument --max-size: not allowed with argument --coarse-to-fine",
        ),
    ],
)
def test_bad_arguments_are_refused_before_running(model_dir, pair, tmp_path, capsys, flags, message):
    values = {"left": pair[0], "right": pair[1], "root": tmp_path}
    output = tmp_path / "out"
    assert predict(model_dir, *(flag.format(**values) for flag in flags), "--output", output) == 2
    error = capsys.readouterr().err
    assert re.search(message, error), error
    assert not output.exists()


def test_unmatched_folder_images_are_listed(model_dir, tmp_path, capsys):
    write_view(tmp_path / "left" / "a.png", 0)
    write_view(tmp_path / "left" / "b.png", 1)
    write_view(tmp_path / "right" / "a.png", 2)
    assert (
        predict(model_dir, "--left", tmp_path / "left", "--right", tmp_path / "right", "--output", tmp_path / "o") == 2
    )
    assert "No right image in" in capsys.readouterr().err


def test_missing_model_is_reported(pair, tmp_path, capsys):
    flags = ("--left", pair[0], "--right", pair[1], "--output", tmp_path / "out")
    assert predict(tmp_path / "no_model", *flags) == 2
    assert "no_model: no such local folder" in capsys.readouterr().err
    assert predict("does/not/exist", *flags) == 2
    assert "--model does/not/exist: no such local folder (and not a Hub id" in capsys.readouterr().err


def test_a_model_of_another_type_or_a_truncated_one_is_named(model_dir, pair, tmp_path, capsys):
    flags = ("--left", pair[0], "--right", pair[1], "--output", tmp_path / "out")
    bert = tmp_path / "bert"
    BertModel(BertConfig(vocab_size=8, hidden_size=8, num_hidden_layers=1, num_attention_heads=2)).save_pretrained(
        bert
    )
    assert predict(bert, *flags) == 2
    assert "needs a ViTAStereo model (model_type 'vitastereo'), got a BertModel (model_type 'bert')" in (
        capsys.readouterr().err
    )
    truncated = tmp_path / "truncated"
    shutil.copytree(model_dir, truncated)
    weights = truncated / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    assert predict(truncated, *flags) == 2
    error = capsys.readouterr().err
    assert f"{weights} cannot be read" in error
    # One message, not transformers' pipeline loader listing each class it tried with its traceback.
    assert "Traceback" not in error and "Could not load model" not in error, error
    assert not (tmp_path / "out").exists()


def test_bfloat16_run_writes_float32_disparity(model_dir, pair, tmp_path, native_bfloat16, monkeypatch):
    monkeypatch.setattr("vitas_hf.hardware._warn_emulated_bfloat16", hardware._warn_emulated_bfloat16.__wrapped__)
    output = tmp_path / "out"
    flags = ("--left", pair[0], "--right", pair[1], "--output", output, "--dtype", "bfloat16", "--num-iterations", "1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert predict(model_dir, *flags) == 0
    slower = [str(warning.message) for warning in caught if "slower than float32" in str(warning.message)]
    assert len(slower) == (0 if native_bfloat16 else 1)  # once, and only where bfloat16 is emulated
    disparity = read_pfm(output / "scene_L_disp.pfm")
    assert disparity.dtype == np.float32 and np.isfinite(disparity).all()
    assert torch.from_numpy(disparity).shape == (HEIGHT, WIDTH)


def test_auto_dtype_is_printed_once(model_dir, pair, tmp_path, capsys, native_bfloat16):
    flags = ("--left", pair[0], "--right", pair[1], "--output", tmp_path / "out", "--num-iterations", "1")
    assert predict(model_dir, *flags) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("dtype:")]
    reason = "this CPU computes bfloat16 natively" if native_bfloat16 else "this CPU has no native bfloat16"
    assert lines == [f"dtype: {'bfloat16' if native_bfloat16 else 'float32'} ({reason})"]


def test_compile_compiles_the_repeated_blocks(model_dir, pair, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(
        "vitas_hf.ViTAStereoModel.compile_repeated_blocks", lambda model, **options: calls.append(options) or model
    )
    flags = ("--left", pair[0], "--right", pair[1], "--output", tmp_path / "out", "--num-iterations", "1", "--compile")
    assert predict(model_dir, *flags) == 0
    assert calls == [{}]
    assert (tmp_path / "out" / "scene_L_disp.pfm").is_file()


def test_auto_iterations_are_counted_in_the_summary(model_dir, pair, tmp_path, capsys):
    """`--num-iterations auto`: each pair stops by itself, and the summary says how many iterations the pairs took."""
    flags = ("--left", pair[0], "--right", pair[1], "--no-pair-check", "--num-iterations", "auto")
    assert predict(model_dir, *flags, "--tolerance", "1000", "--output", tmp_path / "loose") == 0
    assert "pairs/s), iterations per pair 1.0 (auto; 1 to 1) (outputs in" in capsys.readouterr().out
    assert predict(model_dir, *flags, "--tolerance", "1e-9", "--output", tmp_path / "tight") == 0
    eval_iterations = ViTAStereoConfig.from_pretrained(model_dir).eval_iterations
    expected = f"iterations per pair {eval_iterations:.1f} (auto; {eval_iterations} to {eval_iterations})"
    assert expected in capsys.readouterr().out
    assert predict(model_dir, "--left", pair[0], "--right", pair[1], "--output", tmp_path / "fixed") == 0
    assert "iterations per pair" not in capsys.readouterr().out
