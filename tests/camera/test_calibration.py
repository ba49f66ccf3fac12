"""Units and plausibility: a unit a format defines is not contradicted; odd baselines and principal points warn."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest

from vitas_hf.camera import CalibrationError, CalibrationWarning, StereoRectifier, read_calibration

MIDDLEBURY = "cam0=[500 0 320; 0 500 240; 0 0 1]\ncam1=[500 0 330; 0 500 240; 0 0 1]\ndoffs=10\nbaseline={}\n"
KITTI = "P2: 700 0 600 0 0 700 180 0 0 0 1 0\nP3: 700 0 600 -378 0 700 180 0 0 0 1 0\n"  # 0.54 m, no image size
OPENCV = "%YAML:1.0\nK1: [500, 0, 320, 0, 500, 240, 0, 0, 1]\nD1: [0, 0, 0, 0, 0]\nK2: [500, 0, 320, 0, 500, 240, 0, 0, 1]\nD2: [0, 0, 0, 0, 0]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [{}, 0, 0]\n"  # noqa: E501
RECTIFIED = {"focal_length": 500.0, "cx": 320.0, "cy": 240.0, "baseline": 0.1, "doffs": 0.0}


def test_a_unit_other_than_the_one_a_format_defines_is_refused(tmp_path):
    (tmp_path / "calib.txt").write_text(MIDDLEBURY.format(193.0))
    (tmp_path / "000000.txt").write_text(KITTI)
    (tmp_path / "rectified_calibration.json").write_text(json.dumps(RECTIFIED))
    assert read_calibration(tmp_path / "calib.txt", "mm").translation[0] == pytest.approx(-0.193)
    refusals = {
        ("calib.txt", "m"): "a Middlebury calib.txt's baseline is in mm by its format's definition; baseline_unit "
        "'m' contradicts it (convert the file to mm, or leave the unit out)",
        ("000000.txt", "mm"): "a KITTI calibration's translation is in m by its format's definition; baseline_unit "
        "'mm' contradicts it (convert the file to m, or leave the unit out)",
        ("rectified_calibration.json", "mm"): "a rectified_calibration.json's baseline is in m by its format's",
    }
    for (name, unit), message in refusals.items():
        with pytest.raises(CalibrationError, match=f"^{re.escape(str(tmp_path / name))}: {re.escape(message)}"):
            read_calibration(tmp_path / name, unit)
        read_calibration(tmp_path / name, {"m": "mm", "mm": "m"}[unit])  # the format's own unit is accepted
    for name in ("calib.txt", "000000.txt", "rectified_calibration.json"):
        with pytest.raises(CalibrationError, match=r"baseline_unit must be one of m, mm, got 'cm'"):
            read_calibration(tmp_path / name, "cm")


def test_an_opencv_translation_is_in_the_unit_given(tmp_path):
    (tmp_path / "stereo.yaml").write_text(OPENCV.format(-120.0))
    assert read_calibration(tmp_path / "stereo.yaml", "mm").translation[0] == pytest.approx(-0.12)
    with pytest.warns(CalibrationWarning, match=r"the baseline is 120 m, outside the 1 mm to 10 m of stereo rigs"):
        assert read_calibration(tmp_path / "stereo.yaml", "m").translation[0] == pytest.approx(-120)


@pytest.mark.parametrize(
    ("name", "text", "unit", "baseline"),
    [
        ("stereo.yaml", OPENCV.format(-193.0), "m", "193"),
        ("stereo.yaml", OPENCV.format(-1e-9), "mm", "1e-12"),
        ("calib.txt", MIDDLEBURY.format(0.193), None, "0.000193"),  # metres written in a mm file
    ],
)
def test_an_implausible_baseline_warns_and_a_plausible_one_does_not(tmp_path, name, text, unit, baseline):
    (tmp_path / name).write_text(text)
    message = (
        f"{tmp_path / name}: the baseline is {baseline} m, outside the 1 mm to 10 m of stereo rigs; check the unit "
        "of the file's baseline or translation"
    )
    with pytest.warns(CalibrationWarning, match=f"^{re.escape(message)}$"):
        read_calibration(tmp_path / name, unit)
    (tmp_path / "calib.txt").write_text(MIDDLEBURY.format(193.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_calibration(tmp_path / "calib.txt")


def test_a_principal_point_outside_the_images_warns_once_per_size(tmp_path):
    (tmp_path / "000000.txt").write_text(KITTI)  # no image size: KITTI's benchmark calibrations state none
    rectifier = StereoRectifier(read_calibration(tmp_path / "000000.txt"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rectifier.rectified_calibration((320, 240))
        rectifier.rectified_calibration((320, 240))
    messages = [str(warning.message) for warning in caught if warning.category is CalibrationWarning]
    assert messages == [
        f"{tmp_path / '000000.txt'}: the {camera} camera's principal point (600.0, 180.0) lies outside the 320x240 "
        "image; is the calibration for images of this size?"
        for camera in ("left", "right")
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rectifier.rectified_calibration((1242, 375))


def test_an_unrectified_rigs_principal_points_are_checked_too(tmp_path):
    (tmp_path / "stereo.yaml").write_text(
        OPENCV.format(-60.0)
        .replace("K2: [500, 0, 320, 0, 500, 240", "K2: [500, 0, 660, 0, 500, 240")
        .replace("D1: [0, 0, 0, 0, 0]", "D1: [-0.05, 0, 0, 0, 0]")
    )
    calibration = read_calibration(tmp_path / "stereo.yaml", "mm")
    assert not calibration.is_rectified
    with pytest.warns(CalibrationWarning, match=r"the right camera's principal point \(660.0, 240.0\) lies outside"):
        StereoRectifier(calibration).rectified_calibration((640, 480))
    assert np.isfinite(StereoRectifier(calibration).rectified_calibration((700, 480)).focal_length)
