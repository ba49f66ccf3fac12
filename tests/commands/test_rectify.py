"""`vitas-hf rectify`: rectified pairs and their calibration from an OpenCV calibration file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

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
