"""
Rectification of a synthetic unrectified rig: rows aligned, depth kept, maps once per size, Q as OpenCV's, bit depth
and channels kept.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vitas_hf.camera import (
    CalibrationError,
    StereoCalibration,
    StereoRectifier,
    check_rectified,
    read_calibration,
)
from vitas_hf.data.io import ImageWarning, read_image, write_image
from vitas_hf.data.synthetic import SyntheticSceneConfig, SyntheticStereoGenerator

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


def test_16_bit_gray_and_rgba_views_keep_their_depth_through_the_rectifier_and_the_writer(scene, rig, tmp_path):
    calibration, _ = rig
    rectifier = StereoRectifier(calibration)
    gray = cv2.cvtColor(scene.left, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257
    cv2.imwrite(str(tmp_path / "gray16.png"), gray)
    cv2.imwrite(str(tmp_path / "rgba.png"), cv2.cvtColor(scene.left, cv2.COLOR_RGB2BGRA))
    with pytest.warns(ImageWarning, match="rgba.png: its alpha channel is dropped"):
        views = {name: read_image(tmp_path / f"{name}.png", keep_depth=True) for name in ("gray16", "rgba")}
    expected = {"gray16": (np.uint16, (HEIGHT, WIDTH)), "rgba": (np.uint8, (HEIGHT, WIDTH, 3))}
    for name, view in views.items():
        rectified, _ = rectifier.rectify(view, view)
        assert (rectified.dtype, rectified.shape) == expected[name]
        assert rectified.max() > 255 if name == "gray16" else rectified.max() > 0  # the data, not a blank frame
        write_image(tmp_path / f"{name}_rectified.png", rectified)
        read = read_image(tmp_path / f"{name}_rectified.png", keep_depth=True)
        assert (read.dtype, read.shape) == expected[name]
        np.testing.assert_array_equal(read, rectified)
    single = rectifier.rectify(gray[..., None], gray[..., None])[0]
    assert single.shape == (HEIGHT, WIDTH, 1)  # remap alone returns (H, W)
    np.testing.assert_array_equal(single[..., 0], rectifier.rectify(gray, gray)[0])
