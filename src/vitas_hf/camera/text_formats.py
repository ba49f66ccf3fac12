"""
Calibrations of rigs rectified already, in `key: value` / `key=value` text files: KITTI's and Middlebury's.

- KITTI: the raw recordings' `calib_cam_to_cam.txt` (and KITTI 2015's `calib_cam_to_cam/*.txt`), from `P_rect_02`,
  `P_rect_03` and `S_rect_02`, and the stereo benchmarks' `calib/*.txt`, from `P2` and `P3` (both describe the
  rectified colour cameras);
- Middlebury `calib.txt`: `cam0`, `cam1`, `doffs`, `baseline` (millimetres), `width`, `height`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .calibration import BASELINE_UNITS, CalibrationError, StereoCalibration
from .entries import number_entry, read_key_values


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


def read_kitti(path: Path) -> StereoCalibration:
    """A KITTI raw (`P_rect_02`, `P_rect_03`, `S_rect_02`) or benchmark (`P2`, `P3`) calibration file."""
    source = str(path)
    entries = read_key_values(path, ":")
    if "P_rect_02" in entries:
        size = (
            tuple(int(value) for value in number_entry(entries, "S_rect_02", source, 2))
            if "S_rect_02" in entries
            else None
        )
        keys = ("P_rect_02", "P_rect_03")
    else:
        size, keys = None, ("P2", "P3")
    left, right = (number_entry(entries, key, source, 12) for key in keys)
    return rig_from_rectified_projections(left, right, keys, size, source)


def read_middlebury(path: Path) -> StereoCalibration:
    """A Middlebury 2014 / 2021 `calib.txt`: `cam0`, `cam1`, `doffs`, `baseline` (mm), `width`, `height`."""
    source = str(path)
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


__all__ = ["read_kitti", "read_middlebury", "rig_from_rectified_projections"]
