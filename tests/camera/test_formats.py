"""Calibration files: every format parses to the same rig; bad files are one-line errors naming file and key."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vitas_hf.camera import CalibrationError, RectifiedCalibration, StereoRectifier, read_calibration

MOTORCYCLE = Path(__file__).resolve().parents[2] / "examples" / "data" / "motorcycle"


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
