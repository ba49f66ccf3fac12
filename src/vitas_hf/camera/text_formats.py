"""
Calibrations of rigs rectified already, in `key: value` / `key=value` text files: KITTI's and Middlebury's.

- KITTI: the raw recordings' `calib_cam_to_cam.txt` (and KITTI 2015's `calib_cam_to_cam/*.txt`), from
  `P_rect_0<i>` and `S_rect_0<i>` (the image size, enforced), and the stereo, object and odometry benchmarks'
  `calib/*.txt`, from `P<i>` (no image size): the rectified colour cameras 2 and 3 by default, the grey cameras 0
  and 1 with `kitti_cameras="grey"` ([`KITTI_CAMERA_PAIRS`]). `P[0, 3] = -f * (camera x)` in metres.
- Middlebury `calib.txt`: `cam0`, `cam1`, `doffs`, `baseline` (millimetres by the format's definition), `width`,
  `height` (enforced when given).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .calibration import BASELINE_UNITS, CalibrationError, StereoCalibration, check_defined_unit
from .entries import number_entry, read_key_values

KITTI_CAMERA_PAIRS = {"colour": (2, 3), "grey": (0, 1)}
"""KITTI's rectified camera pairs by name: (left, right) camera numbers (0, 1 grey; 2, 3 colour)."""
KITTI_DEFAULT_CAMERAS = "colour"


def rig_from_rectified_projections(
    left: np.ndarray, right: np.ndarray, keys: tuple[str, str], image_size, source: str
) -> StereoCalibration:
    """The rig of two rectified 3x4 projection matrices (KITTI's `P2`, `P3`): `P[0, 3] = -f * (camera x)`."""
    left, right = left.reshape(3, 4), right.reshape(3, 4)
    focal_length = left[0, 0]
    if not focal_length > 0:
        raise CalibrationError(f"{source}: {keys[0]} has a focal length that is not positive")
    baseline = (left[0, 3] - right[0, 3]) / focal_length
    if baseline == 0:
        raise CalibrationError(f"{source}: {keys[0]} and {keys[1]} give a zero baseline")
    return StereoCalibration(
        left[:, :3], np.zeros(5), right[:, :3], np.zeros(5), np.eye(3), np.array([-baseline, 0, 0]), image_size, source
    )


def read_kitti(path: Path, baseline_unit: str | None = None, kitti_cameras: str | None = None) -> StereoCalibration:
    """
    A KITTI raw (`P_rect_0<i>`, `S_rect_0<i>`) or benchmark (`P<i>`) calibration file, the camera pair
    `kitti_cameras` (`"colour"`, the default, or `"grey"`); `baseline_unit` may only be `"m"`, KITTI's.
    """
    source = str(path)
    check_defined_unit(baseline_unit, "m", "a KITTI calibration's translation", source)
    cameras = kitti_cameras or KITTI_DEFAULT_CAMERAS
    if cameras not in KITTI_CAMERA_PAIRS:
        raise CalibrationError(
            f"{source}: kitti_cameras must be one of {', '.join(KITTI_CAMERA_PAIRS)}, got {kitti_cameras!r}"
        )
    left_camera, right_camera = KITTI_CAMERA_PAIRS[cameras]
    entries = read_key_values(path, ":")
    size = None
    if any(key.startswith("P_rect_") for key in entries):
        keys = (f"P_rect_0{left_camera}", f"P_rect_0{right_camera}")
        size_key = f"S_rect_0{left_camera}"
        if size_key in entries:
            size = tuple(int(value) for value in number_entry(entries, size_key, source, 2))
    else:
        keys = (f"P{left_camera}", f"P{right_camera}")
    left, right = (number_entry(entries, key, source, 12) for key in keys)
    return rig_from_rectified_projections(left, right, keys, size, source)


def read_middlebury(path: Path, baseline_unit: str | None = None) -> StereoCalibration:
    """
    A Middlebury 2014 / 2021 `calib.txt`: `cam0`, `cam1`, `doffs`, `baseline` (mm), `width`, `height`;
    `baseline_unit` may only be `"mm"`, the format's.
    """
    source = str(path)
    check_defined_unit(baseline_unit, "mm", "a Middlebury calib.txt's baseline", source)
    entries = read_key_values(path, "=")
    left, right = (number_entry(entries, key, source, 9).reshape(3, 3) for key in ("cam0", "cam1"))
    baseline = number_entry(entries, "baseline", source, 1)[0] * BASELINE_UNITS["mm"]
    doffs = number_entry(entries, "doffs", source, 1)[0]
    if not math.isclose(right[0, 2] - left[0, 2], doffs, rel_tol=1e-3, abs_tol=1e-3):
        raise CalibrationError(
            f"{source}: doffs = {doffs} but cam1's cx - cam0's cx = {right[0, 2] - left[0, 2]:.6g}; they must agree"
        )
    if ("width" in entries) != ("height" in entries):
        raise CalibrationError(f"{source}: give both width and height, or neither")
    size = None
    if "width" in entries:
        size = (int(number_entry(entries, "width", source, 1)[0]), int(number_entry(entries, "height", source, 1)[0]))
    if baseline == 0:
        raise CalibrationError(f"{source}: baseline is zero")
    return StereoCalibration(
        left, np.zeros(5), right, np.zeros(5), np.eye(3), np.array([-baseline, 0, 0]), size, source
    )


__all__ = [
    "KITTI_CAMERA_PAIRS",
    "KITTI_DEFAULT_CAMERAS",
    "read_kitti",
    "read_middlebury",
    "rig_from_rectified_projections",
]
