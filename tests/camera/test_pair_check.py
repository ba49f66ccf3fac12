"""
The ORB check of a pair: silent on the example, fires on swapped, rotated and identical views, and never raises on a
pair it cannot check (it says why).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vitas_hf.camera import PairCheck, check_rectified
from vitas_hf.data import read_image

MOTORCYCLE = Path(__file__).resolve().parents[2] / "examples" / "data" / "motorcycle"


@pytest.fixture(scope="module")
def motorcycle() -> tuple[np.ndarray, np.ndarray]:
    return read_image(MOTORCYCLE / "im0.png"), read_image(MOTORCYCLE / "im1.png")


def test_pair_checks_fire_on_swapped_and_rotated_pairs_and_not_on_the_example(motorcycle):
    left, right = motorcycle
    example = check_rectified(left, right)
    assert example.conclusive and example.rectified and not example.swapped
    assert example.outcome == "rectified" and example.warning("im0") is None
    swapped = check_rectified(right, left)
    assert swapped.swapped and swapped.outcome == "swapped"
    assert swapped.warning("im0") == (
        f"im0: the views look swapped ({100 * swapped.negative_share:.0f}% of {swapped.matches} ORB matches lie to "
        "the right in the right view); swap --left and --right"
    )
    turn = cv2.getRotationMatrix2D((right.shape[1] / 2, right.shape[0] / 2), 1.0, 1.0)
    rotated = check_rectified(left, cv2.warpAffine(right, turn, right.shape[1::-1]))
    assert not rotated.rectified and not rotated.swapped and rotated.outcome == "not_rectified"
    assert rotated.warning("im0").startswith("im0: the pair does not look rectified (median vertical offset 1.")
    assert rotated.warning("im0").endswith("more than 1 px); pass --calibration FILE to rectify it")
    assert rotated.warning("im0", calibrated=True).endswith("; the calibration may not be this rig's")


def test_pairs_the_check_cannot_read_are_inconclusive_with_a_reason_not_an_error(motorcycle):
    rng = np.random.default_rng(0)
    left = motorcycle[0]
    cases = {
        "a 1x1 pair": (np.zeros((1, 1, 3), np.uint8), np.ones((1, 1, 3), np.uint8), "the views are 1x1 px"),
        "a tiny crop": (left[:30, :40], left[1:31, :40], "the views are 40x30 px; ORB needs at least 64 px each way"),
        "a long strip": (
            rng.integers(0, 256, (40, 3000), np.uint8),
            rng.integers(0, 256, (40, 3000), np.uint8),
            "the views are 3000x40 px (1280x17 shrunk for the check); ORB needs at least 64 px",
        ),
        "blank views": (np.zeros((200, 300), np.uint8), np.full((200, 300), 7, np.uint8), "no ORB features in either"),
        "noise": (
            rng.integers(0, 256, (80, 80, 3), np.uint8),
            rng.integers(0, 256, (80, 80, 3), np.uint8),
            "ORB matches",
        ),
        "views of two sizes": (left, left[:-1], "the views differ (741x500 uint8 and 741x499 uint8)"),
        "int32 views": (left.astype(np.int32), left.astype(np.int32) + 1, "pixel type int32"),
        "two-channel views": (left[..., :2], left[..., 1:], "an image of shape (500, 741, 2)"),
    }
    for name, (first, second, reason) in cases.items():
        check = check_rectified(first, second)
        assert check.outcome == "inconclusive" and not check.conclusive, name
        assert check.rectified and not check.swapped, name  # inconclusive: nothing claimed either way
        assert reason in check.reason, (name, check.reason)
        assert check.warning(name) == f"{name}: cannot check the pair: {check.reason}"


def test_identical_views_are_their_own_outcome(motorcycle):
    left, right = motorcycle
    for views in ((left, left.copy()), (np.zeros((1, 1, 3), np.uint8),) * 2):
        same = check_rectified(*views)
        assert same.identical and same.outcome == "identical" and same.conclusive
        assert same.warning("im0") == (
            "im0: the left and right images are identical (no depth); give the two cameras' views"
        )
    _, encoded = cv2.imencode(".jpg", left, [cv2.IMWRITE_JPEG_QUALITY, 80])
    reencoded = check_rectified(left, cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED))
    assert not reencoded.identical and reencoded.outcome == "identical" and reencoded.still_share > 0.9
    assert reencoded.warning("im0").startswith("im0: the left and right images are nearly identical (9")
    assert "no parallax, no depth" in reencoded.warning("im0")
    assert check_rectified(left, right).still_share == 0.0


def test_16_bit_grayscale_and_rgba_views_are_checked_like_rgb(motorcycle):
    left, right = motorcycle
    rgb = check_rectified(left, right)
    gray = [cv2.cvtColor(view, cv2.COLOR_RGB2GRAY) for view in (left, right)]
    twelve_bits = [view.astype(np.uint16) * 16 for view in gray]  # a 12-bit camera's range in a 16-bit PNG
    for name, views in {
        "gray": gray,
        "gray (H, W, 1)": [view[..., None] for view in gray],
        "12-bit gray": twelve_bits,
        "RGBA": [np.dstack([view, np.full(view.shape[:2], 255, np.uint8)]) for view in (left, right)],
        "float": [view / 255.0 for view in (left, right)],
    }.items():
        check = check_rectified(*views)
        assert check.outcome == "rectified" and check.matches > 0.8 * rgb.matches, (name, check)
        assert check_rectified(views[1], views[0]).outcome == "swapped", name


def test_a_check_built_by_hand_reads_as_its_fields():
    assert PairCheck(100, 0.2, 0.0).outcome == "rectified"
    assert PairCheck(100, 2.0, 0.9).outcome == "not_rectified"
    assert PairCheck(reason="why").warning("a") == "a: cannot check the pair: why"
