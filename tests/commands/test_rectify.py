"""`vitas-hf rectify`: rectified pairs and their calibration from an OpenCV calibration file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.camera.test_formats import ros_camera_info
from tests.commands.test_predict_camera import MOTORCYCLE
from tests.helpers.dataset_writers import write_image
from vitas_hf.camera import read_calibration
from vitas_hf.cli import main
from vitas_hf.data import read_image


def test_rectify_writes_rectified_pairs_and_their_calibration(tmp_path, capsys):
    left, right = (read_image(MOTORCYCLE / name)[150:342, 200:456] for name in ("im0.png", "im1.png"))
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    storage = cv2.FileStorage(str(tmp_path / "rig.json"), cv2.FILE_STORAGE_WRITE)
    matrix = np.array([[250.0, 0, 128], [0, 250.0, 96], [0, 0, 1]])
    for key, value in (("M1", matrix), ("D1", np.zeros(5)), ("M2", matrix), ("D2", np.zeros(5))):
        storage.write(key, value)
    storage.write("R", cv2.Rodrigues(np.array([0.0, 0.0, 0.02]))[0])
    storage.write("T", np.array([-193.0, 0.0, 0.0]))
    storage.write("image_size", np.array([256.0, 192.0]))
    storage.write("baseline_unit", "mm")
    storage.release()
    flags = ["rectify", "--calibration", str(tmp_path / "rig.json"), "--left", str(tmp_path / "l.png")]
    flags += ["--right", str(tmp_path / "r.png"), "--output", str(tmp_path / "out")]
    assert main(flags) == 0
    assert read_image(tmp_path / "out" / "left" / "l.png").shape == (192, 256, 3)
    assert read_image(tmp_path / "out" / "right" / "l.png").shape == (192, 256, 3)
    assert read_calibration(tmp_path / "out" / "rectified_calibration.json").baseline == pytest.approx(0.193)
    capsys.readouterr()
    assert main(flags) == 2 and "refusing to overwrite" in capsys.readouterr().err


def test_rectify_reads_a_ros_camera_info_pair_and_refuses_flags_of_other_formats(tmp_path, capsys):
    """`--calibration left.yaml --calibration-right right.yaml` (ROS camera_info) rectifies like the OpenCV YAML of
    the same rig; `--kitti-cameras` with a YAML file is one line, exit 2."""
    matrix = np.array([[250.0, 0, 128], [0, 250.0, 96], [0, 0, 1]])
    rotation = cv2.Rodrigues(np.array([0.0, 0.0, 0.02]))[0]
    translation = np.array([-0.193, 0.0, 0.0])
    size = (256, 192)
    r1, r2, p1, p2, *_ = cv2.stereoRectify(
        matrix, np.zeros(5), matrix, np.zeros(5), size, rotation, translation.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )
    for side, rectification, projection in (("left", r1, p1), ("right", r2, p2)):
        (tmp_path / f"{side}.yaml").write_text(
            ros_camera_info(f"stereo/{side}", matrix, np.zeros(5), rectification, projection)
            .replace("image_width: 640", f"image_width: {size[0]}")
            .replace("image_height: 480", f"image_height: {size[1]}")
        )
    left, right = (read_image(MOTORCYCLE / name)[150:342, 200:456] for name in ("im0.png", "im1.png"))
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    flags = ["rectify", "--calibration", str(tmp_path / "left.yaml"), "--left", str(tmp_path / "l.png")]
    flags += ["--right", str(tmp_path / "r.png")]
    right_file = ["--calibration-right", str(tmp_path / "right.yaml")]
    assert main([*flags, *right_file, "--output", str(tmp_path / "out")]) == 0
    assert read_calibration(tmp_path / "out" / "rectified_calibration.json").baseline == pytest.approx(0.193)
    capsys.readouterr()

    assert main([*flags, "--output", str(tmp_path / "no_right")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "give the right camera's file as well" in err and "--calibration-right" in err
    assert main([*flags, *right_file, "--kitti-cameras", "grey", "--output", str(tmp_path / "kitti")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is chosen in KITTI calibrations (.txt) only" in err
    assert not (tmp_path / "no_right").exists() and not (tmp_path / "kitti").exists()


def test_an_implausible_baseline_is_one_warning_line(tmp_path, capsys):
    """A CalibrationWarning (a 193 m baseline: T given in mm, read as m) prints as one line `warning: ...`."""
    storage = cv2.FileStorage(str(tmp_path / "rig.yaml"), cv2.FILE_STORAGE_WRITE)
    matrix = np.array([[250.0, 0, 128], [0, 250.0, 96], [0, 0, 1]])
    for key, value in (("K1", matrix), ("D1", np.zeros(5)), ("K2", matrix), ("D2", np.zeros(5)), ("R", np.eye(3))):
        storage.write(key, value)
    storage.write("T", np.array([-193.0, 0.0, 0.0]))
    storage.release()
    left, right = (read_image(MOTORCYCLE / name)[150:342, 200:456] for name in ("im0.png", "im1.png"))
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    flags = ["rectify", "--calibration", str(tmp_path / "rig.yaml"), "--baseline-unit", "m"]
    assert main([*flags, "--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"), "--output",
                 str(tmp_path / "out")]) == 0  # fmt: skip
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line.lower()]
    assert len(warnings) == 1 and warnings[0].startswith("warning: ") and "193" in warnings[0], warnings
