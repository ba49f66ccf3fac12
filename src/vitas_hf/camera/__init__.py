"""
Stereo cameras: calibration files, rectification, pair checks and point clouds.

- `calibration`: [`StereoCalibration`] (a rig: K1, D1, K2, D2, R, T) and [`RectifiedCalibration`] (the rectified
  pair: focal length, principal point, baseline, `doffs`, `Q`; depth from disparity).
- `formats`: [`read_calibration`], which reads OpenCV, ROS `camera_info`, Kalibr, KITTI, Middlebury and
  `rectified_calibration.json` files through `opencv_format`, `ros_formats` and `text_formats`; `documents` reads
  YAML / XML / JSON files into trees, `entries` numbers out of them and the one `calib.txt` parser,
  [`read_key_values`]. A baseline outside 1 mm to 10 m or a principal point outside the image warns
  ([`CalibrationWarning`]).
- `rectification`: [`StereoRectifier`] (OpenCV's `stereoRectify` + `remap`, maps computed once per image size).
- `pair_check`: [`check_rectified`] (does a pair look rectified, in the right order and of two different views? ORB
  matches; a pair it cannot check is inconclusive with a reason, never an error) and its [`PairCheck`], whose
  `warning(name)` is the line to print.
- `pointcloud`: [`disparity_to_points`], [`write_ply`], [`read_ply`].
"""

from .calibration import (
    BASELINE_UNITS,
    PLAUSIBLE_BASELINE,
    RECTIFIED_TOLERANCE,
    CalibrationError,
    CalibrationWarning,
    RectifiedCalibration,
    StereoCalibration,
)
from .entries import read_key_values
from .formats import KNOWN_FORMATS, OPENCV_SUFFIXES, read_calibration
from .pair_check import (
    IDENTICAL_SHARE,
    MAX_CHECK_SIZE,
    MIN_CHECK_SIZE,
    MIN_MATCHES,
    ORB_FEATURES,
    STILL_OFFSET,
    PairCheck,
    PairOutcome,
    check_rectified,
)
from .pointcloud import PlyFileError, disparity_to_points, read_ply, write_ply
from .rectification import StereoRectifier
from .text_formats import KITTI_CAMERA_PAIRS

__all__ = [
    "BASELINE_UNITS",
    "IDENTICAL_SHARE",
    "KITTI_CAMERA_PAIRS",
    "KNOWN_FORMATS",
    "MAX_CHECK_SIZE",
    "MIN_CHECK_SIZE",
    "MIN_MATCHES",
    "OPENCV_SUFFIXES",
    "ORB_FEATURES",
    "PLAUSIBLE_BASELINE",
    "RECTIFIED_TOLERANCE",
    "STILL_OFFSET",
    "CalibrationError",
    "CalibrationWarning",
    "PairCheck",
    "PairOutcome",
    "PlyFileError",
    "RectifiedCalibration",
    "StereoCalibration",
    "StereoRectifier",
    "check_rectified",
    "disparity_to_points",
    "read_calibration",
    "read_key_values",
    "read_ply",
    "write_ply",
]
