"""`vitas-hf predict` with a camera: calibration, lr check, PLY, pair checks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import PIL.Image
import pytest
import torch

from tests.helpers import tiny_model
from tests.helpers.dataset_writers import write_image
from vitas_hf.camera import read_calibration
from vitas_hf.cli import main
from vitas_hf.commands import build_parser
from vitas_hf.commands.predict import camera_from_arguments
from vitas_hf.data import read_image, read_pfm
from vitas_hf.pointcloud import read_ply
from vitas_hf.predict_camera import PredictCamera

HEIGHT, WIDTH = 32, 48
MOTORCYCLE = Path(__file__).resolve().parents[2] / "examples" / "data" / "motorcycle"
FOCAL, CX, CY, DOFFS, BASELINE_MM = 60.0, 23.5, 15.5, 2.0, 100.0


@pytest.fixture
def pair(tmp_path) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    return write_image(tmp_path / "in" / "a.png", left), write_image(tmp_path / "in" / "b.png", np.roll(left, -3, 1))


@pytest.fixture(scope="module")
def confident_model_dir(tmp_path_factory) -> Path:
    """The tiny model with its 3D cost aggregation and classifier Kaiming-initialised: with the released
    initialisation a random model's geometry volume is flat, and so is the confidence read from it."""
    model = tiny_model(seed=0)
    torch.manual_seed(0)
    with torch.no_grad():
        for layer in (*model.backend.cost_agg.modules(), model.backend.classifier):
            if isinstance(layer, (torch.nn.Conv3d, torch.nn.ConvTranspose3d)):
                torch.nn.init.kaiming_normal_(layer.weight, mode="fan_out", nonlinearity="relu")
    path = tmp_path_factory.mktemp("confident_model")
    model.save_pretrained(path)
    return path


def middlebury(path: Path, width: int = WIDTH, height: int = HEIGHT) -> Path:
    path.write_text(
        f"cam0=[{FOCAL} 0 {CX}; 0 {FOCAL} {CY}; 0 0 1]\ncam1=[{FOCAL} 0 {CX + DOFFS}; 0 {FOCAL} {CY}; 0 0 1]\n"
        f"doffs={DOFFS}\nbaseline={BASELINE_MM}\nwidth={width}\nheight={height}\n"
    )
    return path


def predict(model_dir: Path, *flags) -> int:
    return main(["predict", "--model", str(model_dir), "--num-iterations", "1", *map(str, flags)])


def test_calibration_lr_check_and_ply(model_dir, pair, tmp_path, capsys):
    output, calibration = tmp_path / "out", middlebury(tmp_path / "calib.txt")
    flags = ("--left", pair[0], "--right", pair[1], "--output", output, "--calibration", calibration)
    assert predict(model_dir, *flags, "--lr-check", "--save-ply", "--no-pair-check") == 0
    assert sorted(path.name for path in output.iterdir()) == [
        "a.ply", "a_color.png", "a_depth.pfm", "a_disp.pfm", "a_disp.png", "a_valid.png",
    ]  # fmt: skip
    disparity, depth = read_pfm(output / "a_disp.pfm"), read_pfm(output / "a_depth.pfm")
    valid = np.asarray(PIL.Image.open(output / "a_valid.png"))
    assert valid.shape == (HEIGHT, WIDTH) and valid.dtype == np.uint8
    assert set(np.unique(valid)) <= {0, 255}
    valid = valid > 0
    assert np.isfinite(disparity).all()  # the disparity keeps every pixel; depth only the valid ones
    np.testing.assert_allclose(depth[valid], FOCAL * BASELINE_MM / 1000 / (disparity[valid] + DOFFS), rtol=1e-5)
    assert (depth[~valid] == 0).all()
    vertices = read_ply(output / "a.ply")
    assert len(vertices["z"]) == np.count_nonzero(valid & (disparity + DOFFS > 0))
    np.testing.assert_allclose(np.sort(vertices["z"]), np.sort(depth[valid & (disparity + DOFFS > 0)]), rtol=1e-5)

    capsys.readouterr()
    (output / "a.ply").write_bytes(b"mine")
    assert predict(model_dir, *flags, "--save-ply") == 2
    assert "refusing to overwrite" in capsys.readouterr().err and (output / "a.ply").read_bytes() == b"mine"


def test_confidence_is_saved_and_blanks_depth_points_and_colours_with_the_lr_check(
    confident_model_dir, pair, tmp_path
):
    """`--save-confidence` writes the 8-bit map (and .npy with --save-npy); `--min-confidence` keeps in depth, the
    PLY and the coloured disparity only the pixels at or above it, and with `--lr-check` only those both keep."""
    calibration = middlebury(tmp_path / "calib.txt")
    flags = ("--left", pair[0], "--right", pair[1], "--calibration", calibration, "--no-pair-check", "--save-npy")
    assert predict(confident_model_dir, *flags, "--save-confidence", "--output", tmp_path / "first") == 0
    confidence = np.load(tmp_path / "first" / "a_confidence.npy")
    picture = np.asarray(PIL.Image.open(tmp_path / "first" / "a_confidence.png"))
    assert picture.dtype == np.uint8 and picture.shape == confidence.shape == (HEIGHT, WIDTH)
    np.testing.assert_array_equal(picture, np.rint(confidence * 255).astype(np.uint8))
    threshold = float(np.median(confidence))  # half the pixels either side
    for lr_check in ((), ("--lr-check",)):
        output = tmp_path / f"out{len(lr_check)}"
        assert (
            predict(
                confident_model_dir, *flags, "--min-confidence", threshold, "--save-ply", *lr_check, "--output", output
            )
            == 0
        )
        kept = confidence >= threshold
        if lr_check:
            kept &= np.asarray(PIL.Image.open(output / "a_valid.png")) > 0
        else:
            assert 0 < kept.sum() < kept.size
        depth, disparity = read_pfm(output / "a_depth.pfm"), read_pfm(output / "a_disp.pfm")
        assert (depth[~kept] == 0).all()
        np.testing.assert_array_equal(depth[kept] > 0, (disparity + DOFFS)[kept] > 0)
        assert len(read_ply(output / "a.ply")["z"]) == np.count_nonzero(kept & (disparity + DOFFS > 0))
        assert (np.asarray(PIL.Image.open(output / "a_color.png"))[~kept] == 0).all()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (("--save-ply",), "--save-ply needs --calibration"),
        (("--calibration", "CALIB", "--focal-length", "10", "--baseline", "1"), "Give --calibration or --focal"),
        (("--calibration", "CALIB", "--save-ply", "--max-depth", "0"), "--max-depth must be positive"),
        (("--calibration", "MISSING"), "MISSING: no such calibration file"),
        (("--min-confidence", "1.5"), "--min-confidence must lie in [0, 1], got 1.5"),
        (("--min-confidence", "-0.1"), "--min-confidence must lie in [0, 1], got -0.1"),
        (("--lr-check", "0"), "argument --lr-check: must be positive, got 0"),  # 0 px keeps nearly nothing
    ],
)
def test_bad_camera_flags_are_refused_before_anything_runs(model_dir, pair, tmp_path, capsys, flags, message):
    calibration = str(middlebury(tmp_path / "calib.txt"))
    flags = [calibration if flag == "CALIB" else str(tmp_path / flag) if flag == "MISSING" else flag for flag in flags]
    assert predict(model_dir, "--left", pair[0], "--right", pair[1], "--output", tmp_path / "out", *flags) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_a_calibration_of_another_size_fails_the_pair_by_name(model_dir, pair, tmp_path, capsys):
    calibration = middlebury(tmp_path / "calib.txt", width=64, height=48)
    flags = ("--left", pair[0], "--right", pair[1], "--output", tmp_path / "out", "--calibration", calibration)
    assert predict(model_dir, *flags) == 1
    assert "calib.txt is for 64x48 images but a is 48x32" in capsys.readouterr().err
    assert not any((tmp_path / "out").iterdir())


def test_an_unrectified_rig_is_rectified_on_the_fly(model_dir, pair, tmp_path):
    storage = cv2.FileStorage(str(tmp_path / "rig.yaml"), cv2.FILE_STORAGE_WRITE)
    matrix = np.array([[FOCAL, 0, CX], [0, FOCAL, CY], [0, 0, 1]])
    for key, value in (("K1", matrix), ("D1", np.zeros(5)), ("K2", matrix), ("D2", np.array([0.01, 0, 0, 0, 0]))):
        storage.write(key, value)
    storage.write("R", cv2.Rodrigues(np.array([0.0, 0.01, 0.0]))[0])
    storage.write("T", np.array([[-0.1], [0.0], [0.0]]))
    storage.release()
    output = tmp_path / "out"
    flags = ("--left", pair[0], "--right", pair[1], "--output", output, "--no-pair-check")
    assert predict(model_dir, *flags, "--calibration", tmp_path / "rig.yaml", "--baseline-unit", "m") == 0
    rectified = read_calibration(output / "rectified_calibration.json")
    assert rectified.baseline == pytest.approx(0.1) and rectified.image_size == (WIDTH, HEIGHT)
    assert (output / "a_depth.pfm").exists()


def camera_of(*flags: str) -> PredictCamera:
    return camera_from_arguments(build_parser().parse_args(["predict", "--output", "o", *flags]))


def test_swapped_and_unrectified_pairs_are_warned_about_and_the_example_is_not(capsys):
    left, right = (read_image(MOTORCYCLE / name) for name in ("im0.png", "im1.png"))
    turn = cv2.getRotationMatrix2D((370, 250), 1.0, 1.0)
    cases = {
        "fine": (left, right),
        "swapped": (right, left),
        "turned": (left, cv2.warpAffine(right, turn, (741, 500))),
    }
    camera = camera_of()
    warnings = {}
    for name, views in cases.items():
        capsys.readouterr()
        assert camera.prepare(name, *views)[0] is views[0]
        warnings[name] = capsys.readouterr().err.strip().splitlines()
    assert warnings["fine"] == []
    assert len(warnings["swapped"]) == 1 and "swapped: the views look swapped" in warnings["swapped"][0]
    assert "swap --left and --right" in warnings["swapped"][0]
    assert len(warnings["turned"]) == 1 and "turned: the pair does not look rectified" in warnings["turned"][0]
    assert "pass --calibration FILE" in warnings["turned"][0]
    camera_of("--no-pair-check").prepare("swapped", right, left)
    assert capsys.readouterr().err == ""


def test_a_pair_the_lr_check_mostly_rejects_is_warned_about(capsys):
    result = {"predicted_disparity": torch.ones(HEIGHT, WIDTH), "valid_mask": torch.zeros(HEIGHT, WIDTH, dtype=bool)}
    result["valid_mask"][:10] = True
    camera_of("--lr-check").complete("a", result, np.zeros((HEIGHT, WIDTH, 3), np.uint8))
    assert "a: the left-right check keeps only 31% of the pixels; are the views swapped" in capsys.readouterr().err
    result["valid_mask"][:] = True
    camera_of("--lr-check").complete("a", result, np.zeros((HEIGHT, WIDTH, 3), np.uint8))
    assert capsys.readouterr().err == ""
