"""Calibration files, rectification of a synthetic unrectified rig, and the ORB checks of a pair (no model)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vitas_hf.camera import (
    CalibrationError,
    RectifiedCalibration,
    StereoCalibration,
    StereoRectifier,
    check_rectified,
    read_calibration,
)
from vitas_hf.data import read_image
from vitas_hf.data.synthetic import SyntheticSceneConfig, SyntheticStereoGenerator

MOTORCYCLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "motorcycle"
HEIGHT, WIDTH = 160, 256
RECTIFIED_MATRIX = np.array([[200.0, 0, 127.5], [0, 200.0, 79.5], [0, 0, 1]])
BASELINE = 0.12


@pytest.fixture(scope="module")
def scene():
    """A rendered rectified pair (the camera `RECTIFIED_MATRIX`, views `BASELINE` apart)."""
    config = SyntheticSceneConfig(
        height=HEIGHT, width=WIDTH, max_disparity=24, min_disparity_range=12, texture_probs=(1, 0, 0, 0, 0)
    )  # photographs only: enough ORB features for the row check
    return SyntheticStereoGenerator(config).render(3, photometric=False)


@pytest.fixture(scope="module")
def rig():
    """An unrectified rig: each camera turned away from the rectified one, its own intrinsics and distortion."""
    left_turn, right_turn = (
        cv2.Rodrigues(np.array(angles))[0] for angles in ([0.02, -0.03, 0.01], [-0.015, 0.02, -0.02])
    )
    matrices = (
        np.array([[210.0, 0, 124.0], [0, 212.0, 83.0], [0, 0, 1]]),
        np.array([[205.0, 0, 131.0], [0, 204.0, 76.0], [0, 0, 1]]),
    )
    distortions = (np.array([-0.04, 0.01, 0, 0, 0]), np.array([0.03, 0, 0, 0, 0]))
    right_centre = np.array([BASELINE, 0, 0])
    calibration = StereoCalibration(
        matrices[0], distortions[0], matrices[1], distortions[1],
        right_turn @ left_turn.T, -right_turn @ right_centre, (WIDTH, HEIGHT), "rig",
    )  # fmt: skip
    return calibration, (left_turn, right_turn)


def unrectify(image: np.ndarray, matrix, distortion, turn) -> np.ndarray:
    """The view of an unrectified camera (same centre as the rectified one, turned by `turn`, with distortion)."""
    columns, rows = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    pixels = np.stack([columns.ravel(), rows.ravel()], axis=1).reshape(-1, 1, 2)
    source = cv2.undistortPoints(pixels, matrix, distortion, R=turn.T, P=RECTIFIED_MATRIX).reshape(HEIGHT, WIDTH, 2)
    return cv2.remap(image, source[..., 0].astype(np.float32), source[..., 1].astype(np.float32), cv2.INTER_LINEAR)


def project(rectified_pixels: np.ndarray, matrix, distortion, turn) -> np.ndarray:
    """Where pixels of a rectified view land in the unrectified camera turned by `turn`."""
    rays = np.linalg.solve(RECTIFIED_MATRIX, np.c_[rectified_pixels, np.ones(len(rectified_pixels))].T).T
    return cv2.projectPoints(rays, cv2.Rodrigues(turn)[0], np.zeros(3), matrix, distortion)[0].reshape(-1, 2)


def test_a_synthetic_rig_rectifies_back_to_aligned_rows(scene, rig):
    calibration, turns = rig
    views = [
        unrectify(image, matrix, distortion, turn)
        for image, matrix, distortion, turn in zip(
            (scene.left, scene.right), (calibration.left_matrix, calibration.right_matrix),
            (calibration.left_distortion, calibration.right_distortion), turns, strict=True,
        )
    ]  # fmt: skip
    assert not calibration.is_rectified
    assert not check_rectified(*views).rectified  # the unrectified pair fails the check

    rectifier = StereoRectifier(calibration)
    rectified_views = rectifier.rectify(*views)
    check = check_rectified(*rectified_views)
    assert check.conclusive and check.vertical_offset < 0.5 and not check.swapped

    # The scene's true correspondences, (x, y) <-> (x - d, y), taken through the rig and rectified: same rows.
    rng = np.random.default_rng(0)
    rows, columns = rng.integers(20, HEIGHT - 20, 300), rng.integers(40, WIDTH - 20, 300)
    left_pixels = np.stack([columns, rows], axis=1).astype(np.float64)
    right_pixels = left_pixels - np.stack([scene.disparity[rows, columns], np.zeros(300)], axis=1)
    landed = [
        rectifier.rectify_points(project(pixels, matrix, distortion, turn), (WIDTH, HEIGHT), view)
        for view, (pixels, matrix, distortion, turn) in enumerate(
            zip((left_pixels, right_pixels), (calibration.left_matrix, calibration.right_matrix),
                (calibration.left_distortion, calibration.right_distortion), turns, strict=True)
        )
    ]  # fmt: skip
    assert np.abs(landed[0][:, 1] - landed[1][:, 1]).max() < 1e-3  # (the issue asks for 0.5 px)
    # and their depth: the rectified camera's f * B / d is the scene's depth f * B / d along the same rays.
    rectified = rectifier.rectified_calibration((WIDTH, HEIGHT))
    assert rectified.baseline == pytest.approx(BASELINE)
    landed_disparity = landed[0][:, 0] - landed[1][:, 0]
    true_depth = RECTIFIED_MATRIX[0, 0] * BASELINE / scene.disparity[rows, columns]
    rays = np.c_[left_pixels, np.ones(300)] @ np.linalg.inv(RECTIFIED_MATRIX).T * true_depth[:, None]
    distance = np.linalg.norm(rays, axis=1)  # depth differs between two rectified frames; distance does not
    landed_rays = np.c_[landed[0], np.ones(300)] - [rectified.cx, rectified.cy, 0]
    landed_rays[:, :2] /= rectified.focal_length
    landed_depth = rectified.focal_length * rectified.baseline / landed_disparity
    np.testing.assert_allclose(np.linalg.norm(landed_rays * landed_depth[:, None], axis=1), distance, rtol=1e-6)


def test_rectifier_computes_its_maps_once_per_size_and_refuses_other_sizes(rig):
    calibration, _ = rig
    rectifier = StereoRectifier(calibration)
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    rectifier.rectify(image, image)
    maps = rectifier._rectified[(WIDTH, HEIGHT)]
    rectifier.rectify(image, image)
    assert rectifier._rectified[(WIDTH, HEIGHT)] is maps and len(rectifier._rectified) == 1
    with pytest.raises(CalibrationError, match=r"^rig is for 256x160 images but left.png is 128x80$"):
        rectifier.rectify(image[::2, ::2], image[::2, ::2], "left.png")


def test_rectified_calibration_json_round_trips_and_q_matches_opencv(rig, tmp_path):
    calibration, _ = rig
    rectified = StereoRectifier(calibration).rectified_calibration((WIDTH, HEIGHT))
    rectified.save(tmp_path / "rectified_calibration.json")
    assert read_calibration(tmp_path / "rectified_calibration.json") == rectified
    q = cv2.stereoRectify(
        calibration.left_matrix, calibration.left_distortion, calibration.right_matrix,
        calibration.right_distortion, (WIDTH, HEIGHT), calibration.rotation, calibration.translation.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )[4]  # fmt: skip
    np.testing.assert_allclose(rectified.Q, q, atol=1e-9)


def write_formats(folder: Path, focal: float, cx: float, cy: float, baseline_m: float, size=(1242, 375)) -> list[Path]:
    """The same rectified rig as an OpenCV YAML / XML / JSON file (T in mm), KITTI raw and benchmark, Middlebury."""
    matrix = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1]])
    paths = []
    for suffix in ("yaml", "xml", "json"):
        storage = cv2.FileStorage(str(folder / f"stereo.{suffix}"), cv2.FILE_STORAGE_WRITE)
        for key, value in (("K1", matrix), ("D1", np.zeros((1, 5))), ("M2", matrix), ("D2", np.zeros((1, 5)))):
            storage.write(key, value)
        storage.write("R", np.eye(3))
        storage.write("T", np.array([[-baseline_m * 1000], [0], [0]]))
        storage.write("image_size", np.array([size], dtype=np.float64))
        storage.write("baseline_unit", "mm")
        storage.release()
        paths.append(folder / f"stereo.{suffix}")
    projections = [np.c_[matrix, [0, 0, 0]], np.c_[matrix, [-focal * baseline_m, 0, 0]]]
    flat = [" ".join(f"{value:.12e}" for value in projection.ravel()) for projection in projections]
    (folder / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
        f"S_rect_02: {size[0]:.6e} {size[1]:.6e}\nR_rect_02: 1 0 0 0 1 0 0 0 1\nP_rect_02: {flat[0]}\n"
        f"S_rect_03: {size[0]:.6e} {size[1]:.6e}\nP_rect_03: {flat[1]}\n"
    )
    (folder / "000000.txt").write_text(f"P0: {flat[0]}\nP1: {flat[1]}\nP2: {flat[0]}\nP3: {flat[1]}\n")
    (folder / "calib.txt").write_text(
        f"cam0=[{focal} 0 {cx}; 0 {focal} {cy}; 0 0 1]\ncam1=[{focal} 0 {cx}; 0 {focal} {cy}; 0 0 1]\n"
        f"doffs=0\nbaseline={baseline_m * 1000}\nwidth={size[0]}\nheight={size[1]}\nndisp=192\n"
    )
    return [*paths, folder / "calib_cam_to_cam.txt", folder / "000000.txt", folder / "calib.txt"]


def test_every_format_parses_to_the_same_rig(tmp_path):
    paths = write_formats(tmp_path, 721.5377, 609.5593, 172.854, 0.5327)
    cameras = [StereoRectifier(read_calibration(path)).rectified_calibration((1242, 375)) for path in paths]
    expected = RectifiedCalibration(721.5377, 609.5593, 172.854, 0.5327, 0.0, (1242, 375))
    for path, camera in zip(paths, cameras, strict=True):
        assert camera.image_size == expected.image_size, path.name
        np.testing.assert_allclose(
            [camera.focal_length, camera.cx, camera.cy, camera.baseline, camera.doffs],
            [expected.focal_length, expected.cx, expected.cy, expected.baseline, expected.doffs],
            rtol=1e-9, atol=1e-9, err_msg=path.name,
        )  # fmt: skip


def test_the_motorcycle_calibration_is_middlebury_scaled_to_the_example():
    camera = StereoRectifier(read_calibration(MOTORCYCLE / "calib.txt")).rectified_calibration((741, 500))
    scale = 741 / 2964
    assert camera.focal_length == pytest.approx(3979.911 * scale)
    assert (camera.cx, camera.cy) == pytest.approx((1244.772 * scale, 1019.507 * scale))
    assert camera.doffs == pytest.approx(124.343 * scale) and camera.baseline == pytest.approx(0.193001)


@pytest.mark.parametrize(
    ("replace", "message"),
    [
        (("T", np.zeros((3, 1))), r"stereo.yaml: T is zero: the two cameras have no baseline"),
        (("R", np.diag([1.0, 1.0, 0.0])), r"stereo.yaml: R is not a rotation \(det 0"),
        (("K1", None), r"stereo.yaml: no K1 or M1 entry"),
        (("T", np.zeros((2, 1)) + 1), r"stereo.yaml: T must have 3 values, got 2"),
        (("T", np.array([[100.0], [0], [0]])), r"stereo.yaml: T\[0\] > 0 puts the right camera to the left"),
    ],
)
def test_bad_opencv_files_are_one_line_errors_naming_file_and_key(tmp_path, replace, message):
    key, value = replace
    storage = cv2.FileStorage(str(tmp_path / "stereo.yaml"), cv2.FILE_STORAGE_WRITE)
    entries = {"K1": np.eye(3) * [[500], [500], [1]], "D1": np.zeros(5), "K2": np.eye(3) * [[500], [500], [1]]}
    entries |= {"D2": np.zeros(5), "R": np.eye(3), "T": np.array([[-60.0], [0], [0]]), key: value}
    for name, entry in entries.items():
        if entry is not None:
            storage.write(name, entry)
    storage.release()
    with pytest.raises(CalibrationError, match=message) as error:
        read_calibration(tmp_path / "stereo.yaml", baseline_unit="mm")
    assert "\n" not in str(error.value)


def test_missing_unit_missing_key_and_unknown_format(tmp_path):
    write_formats(tmp_path, 500, 320, 240, 0.1)
    text = (tmp_path / "stereo.yaml").read_text().replace("baseline_unit: mm", "")
    (tmp_path / "no_unit.yaml").write_text(text)
    with pytest.raises(CalibrationError, match=r"no_unit.yaml: the unit of T is not stated; pass --baseline-unit"):
        read_calibration(tmp_path / "no_unit.yaml")
    assert read_calibration(tmp_path / "no_unit.yaml", baseline_unit="mm").translation[0] == pytest.approx(-0.1)
    (tmp_path / "000001.txt").write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match=r"000001.txt: no P3 entry"):
        read_calibration(tmp_path / "000001.txt")
    (tmp_path / "bad.txt").write_text("cam0=[500 0 320; 0 500 x; 0 0 1]\n")
    with pytest.raises(CalibrationError, match=r"bad.txt: cam0 is malformed"):
        read_calibration(tmp_path / "bad.txt")
    (tmp_path / "notes.txt").write_text("hello\n")
    with pytest.raises(CalibrationError, match=r"notes.txt: not a known calibration format"):
        read_calibration(tmp_path / "notes.txt")
    (tmp_path / "camera.json").write_text(json.dumps({"focal_length": 500, "cx": 1}))
    with pytest.raises(CalibrationError, match=r"camera.json: no cy entry"):
        read_calibration(tmp_path / "camera.json")


def test_pair_checks_fire_on_swapped_and_rotated_pairs_and_not_on_the_example():
    left, right = read_image(MOTORCYCLE / "im0.png"), read_image(MOTORCYCLE / "im1.png")
    example = check_rectified(left, right)
    assert example.conclusive and example.rectified and not example.swapped
    assert check_rectified(right, left).swapped
    turn = cv2.getRotationMatrix2D((right.shape[1] / 2, right.shape[0] / 2), 1.0, 1.0)
    rotated = check_rectified(left, cv2.warpAffine(right, turn, right.shape[1::-1]))
    assert not rotated.rectified and not rotated.swapped
