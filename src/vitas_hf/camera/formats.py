"""
[`read_calibration`]: a calibration file (or a pair of files), whichever of the supported formats it is in, as the
rig it describes.

| format | files | reader |
|---|---|---|
| OpenCV `stereoCalibrate` results (`K1`/`M1`/`cameraMatrix1`, ...) | one `.yaml`/`.yml`/`.xml`/`.json`, or `stereo_calib`'s `intrinsics.yml` + `extrinsics.yml` | `opencv_format` |
| ROS `camera_info` | the left and the right camera's `.yaml` | `ros_formats` |
| Kalibr camera chain | `camchain.yaml` | `ros_formats` |
| KITTI raw `calib_cam_to_cam.txt`, benchmark `calib/*.txt` | one `.txt` | `text_formats` |
| Middlebury 2014 / 2021 `calib.txt` | one `.txt` | `text_formats` |
| what `vitas-hf rectify` writes ([`RectifiedCalibration.save`]) | `rectified_calibration.json` | here |

Every calibration read is checked for a plausible baseline ([`warn_about_baseline`]: a warning, not a refusal).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .calibration import (
    BASELINE_UNITS,
    CalibrationError,
    RectifiedCalibration,
    StereoCalibration,
    check_defined_unit,
    warn_about_baseline,
)
from .documents import DOCUMENT_SUFFIXES, read_document
from .opencv_format import is_opencv_tree, merge_trees, rig_from_opencv_tree
from .ros_formats import is_kalibr_camchain, is_ros_camera_info, rig_from_kalibr_camchain, rig_from_ros_camera_infos
from .text_formats import read_kitti, read_middlebury

OPENCV_SUFFIXES = DOCUMENT_SUFFIXES
"""The suffixes of OpenCV FileStorage files (and of the YAML / JSON formats read like them)."""
KNOWN_FORMATS = (
    "OpenCV .yaml/.xml/.json (K1 or M1 or cameraMatrix1, ..., R, T; stereo_calib's intrinsics.yml with "
    "extrinsics.yml), ROS camera_info (left and right .yaml), Kalibr camchain.yaml, KITTI P0..P3 or "
    "P_rect_00..03, Middlebury cam0/cam1, rectified_calibration.json"
)
"""The formats [`read_calibration`] reads, as its refusals name them."""


def read_rectified_json(entries: Mapping[str, Any], source: str) -> RectifiedCalibration:
    """The camera of a `rectified_calibration.json` ([`RectifiedCalibration.to_dict`]'s entries)."""
    try:
        size = entries.get("image_size")
        return RectifiedCalibration(
            float(entries["focal_length"]),
            float(entries["cx"]),
            float(entries["cy"]),
            float(entries["baseline"]),
            float(entries.get("doffs", 0.0)),
            None if size is None else (int(size[0]), int(size[1])),
            source,
        )
    except KeyError as error:
        raise CalibrationError(f"{source}: no {error.args[0]} entry") from None
    except (TypeError, ValueError, IndexError) as error:
        raise CalibrationError(f"{source}: malformed entry ({error})") from None


def _refuse_second_file(what: str, source: str, second_path: Path | None) -> None:
    if second_path is not None:
        raise CalibrationError(
            f"{source}: {what} is complete in one file; a second file ({second_path}) goes only with a ROS "
            "camera_info (the right camera's) or OpenCV's intrinsics.yml (its extrinsics.yml)"
        )


def _read_document_rig(
    path: Path, baseline_unit: str | None, second_path: Path | None
) -> StereoCalibration | RectifiedCalibration:
    source = str(path)
    tree = read_document(path)
    if "focal_length" in tree:
        _refuse_second_file("a rectified_calibration.json", source, second_path)
        check_defined_unit(baseline_unit, "m", "a rectified_calibration.json's baseline", source)
        return read_rectified_json(tree, source)
    if is_kalibr_camchain(tree):
        _refuse_second_file("a Kalibr camera chain", source, second_path)
        return rig_from_kalibr_camchain(tree, source, baseline_unit)
    if is_ros_camera_info(tree):
        if second_path is None:
            raise CalibrationError(
                f"{source}: a ROS camera_info describes one camera; give the right camera's file as well "
                "(second_path, --calibration-right)"
            )
        second = read_document(second_path)
        if not is_ros_camera_info(second):
            raise CalibrationError(f"{second_path}: not a ROS camera_info (no camera_matrix and projection_matrix)")
        return rig_from_ros_camera_infos(tree, second, (source, str(second_path)), baseline_unit)
    if second_path is not None:
        tree = merge_trees(tree, read_document(second_path), (source, str(second_path)))
        source = f"{source} + {second_path}"
    if not is_opencv_tree(tree) and "camera_matrix" in tree:
        raise CalibrationError(
            f"{source}: a single camera's calibration (camera_matrix without a second camera, R and T, as OpenCV's "
            "calibration sample writes it); a stereo rig is needed"
        )
    if not is_opencv_tree(tree) and "R" not in tree and "T" not in tree:
        raise CalibrationError(f"{source}: not a known calibration format ({KNOWN_FORMATS})")
    return rig_from_opencv_tree(tree, source, baseline_unit)


def _read_text_rig(path: Path, baseline_unit: str | None, kitti_cameras: str | None) -> StereoCalibration:
    source = str(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise CalibrationError(f"{source}: not a text file") from None
    if re.search(r"^\s*cam0\s*=", text, re.MULTILINE):
        if kitti_cameras is not None:
            raise CalibrationError(
                f"{source}: a camera pair (kitti_cameras, --kitti-cameras) is chosen in KITTI calibrations only, "
                "not in a Middlebury calib.txt"
            )
        return read_middlebury(path, baseline_unit)
    if re.search(r"^\s*(P_rect_0\d|P\d)\s*:", text, re.MULTILINE):
        return read_kitti(path, baseline_unit, kitti_cameras)
    if re.search(r"^\s*\[(LEFT|RIGHT)_CAM_", text, re.MULTILINE):
        raise CalibrationError(
            f"{source}: a Stereolabs ZED .conf calibration is not supported; export the rig to OpenCV YAML "
            "(K1, D1, K2, D2, R, T)"
        )
    raise CalibrationError(f"{source}: not a known calibration format ({KNOWN_FORMATS})")


def read_calibration(
    path: str | os.PathLike,
    baseline_unit: str | None = None,
    second_path: str | os.PathLike | None = None,
    kitti_cameras: str | None = None,
) -> StereoCalibration | RectifiedCalibration:
    """
    Reads a calibration in one of the formats of the module docstring.

    Args:
        path: the file (for a two-file calibration: the left camera's `camera_info`, or `intrinsics.yml`).
        baseline_unit: `"m"` or `"mm"`, the unit of the translation. An OpenCV file needs it (or its own
            `baseline_unit` entry, which this overrides); the other formats define theirs (Middlebury mm; KITTI,
            ROS, Kalibr and `rectified_calibration.json` m) and refuse a different one.
        second_path: the second file of a two-file calibration: the right camera's ROS `camera_info`, or OpenCV
            `stereo_calib`'s `extrinsics.yml` (the two OpenCV files in either order). Refused with other formats.
        kitti_cameras: KITTI's camera pair, `"colour"` (cameras 2 and 3: `P2`/`P3`, `P_rect_02`/`03`; the default)
            or `"grey"` (cameras 0 and 1: `P0`/`P1`, `P_rect_00`/`01`). Refused with other formats.

    Returns:
        A [`StereoCalibration`], or the [`RectifiedCalibration`] of a `rectified_calibration.json`. A baseline
        outside 1 mm to 10 m warns ([`CalibrationWarning`], through `warnings`).

    Raises:
        CalibrationError: one line naming the file and the missing or malformed key.
    """
    path = Path(path)
    second_path = None if second_path is None else Path(second_path)
    source = str(path)
    if baseline_unit is not None and baseline_unit not in BASELINE_UNITS:
        raise CalibrationError(
            f"{source}: baseline_unit must be one of {', '.join(BASELINE_UNITS)}, got {baseline_unit!r}"
        )
    for file in (path, second_path):
        if file is not None and not file.is_file():
            raise CalibrationError(f"{file}: no such calibration file")
    if path.suffix.lower() in DOCUMENT_SUFFIXES:
        if kitti_cameras is not None:
            raise CalibrationError(
                f"{source}: a camera pair (kitti_cameras, --kitti-cameras) is chosen in KITTI calibrations (.txt) only"
            )
        calibration = _read_document_rig(path, baseline_unit, second_path)
    else:
        _refuse_second_file("a KITTI or Middlebury calibration", source, second_path)
        calibration = _read_text_rig(path, baseline_unit, kitti_cameras)
    warn_about_baseline(calibration)
    return calibration


__all__ = ["KNOWN_FORMATS", "OPENCV_SUFFIXES", "read_calibration", "read_rectified_json"]
