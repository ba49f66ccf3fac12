"""The ORB check of a pair: silent on the example, fires on swapped and rotated views."""

from __future__ import annotations

from pathlib import Path

import cv2

from vitas_hf.camera import check_rectified
from vitas_hf.data import read_image

MOTORCYCLE = Path(__file__).resolve().parents[2] / "examples" / "data" / "motorcycle"


def test_pair_checks_fire_on_swapped_and_rotated_pairs_and_not_on_the_example():
    left, right = read_image(MOTORCYCLE / "im0.png"), read_image(MOTORCYCLE / "im1.png")
    example = check_rectified(left, right)
    assert example.conclusive and example.rectified and not example.swapped
    assert check_rectified(right, left).swapped
    turn = cv2.getRotationMatrix2D((right.shape[1] / 2, right.shape[0] / 2), 1.0, 1.0)
    rotated = check_rectified(left, cv2.warpAffine(right, turn, right.shape[1::-1]))
    assert not rotated.rectified and not rotated.swapped
