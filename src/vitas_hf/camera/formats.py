"""
[`read_calibration`]: a calibration file, whichever of the supported formats it is in, as the rig it describes.

| format | reader |
|---|---|
| OpenCV `stereoCalibrate` results in `cv2.FileStorage` files (`.yaml`, `.yml`, `.xml`, `.json`) | `opencv_format` |
| KITTI raw `calib_cam_to_cam.txt` and benchmark `calib/*.txt` | `text_formats` |
| Middlebury 2014 / 2021 `calib.txt` | `text_formats` |
| the `rectified_calibration.json` that [`RectifiedCalibration.save`] writes | here |
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from .calibration import CalibrationError, RectifiedCalibration, StereoCalibration
from .opencv_format import read_opencv
from .text_formats import read_kitti, read_middlebury

OPENCV_SUFFIXES = (".yaml", ".yml", ".xml", ".json")


def read_rectified_json(entries: dict, source: str) -> RectifiedCalibration:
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


def read_calibration(
    path: str | os.PathLike, baseline_unit: str | None = None
) -> StereoCalibration | RectifiedCalibration:
    """
    Reads a calibration file in one of the formats of the module docstring.

    Args:
        path: the file.
        baseline_unit: `"m"` or `"mm"`, the unit of an OpenCV file's `T` (overrides its `baseline_unit` entry).

    Returns:
        A [`StereoCalibration`], or the [`RectifiedCalibration`] of a `rectified_calibration.json`.

    Raises:
        CalibrationError: one line naming the file and the missing or malformed key.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise CalibrationError(f"{source}: no such calibration file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            try:
                entries = json.loads(path.read_text())
            except json.JSONDecodeError as error:
                raise CalibrationError(f"{source}: not valid JSON ({error})") from None
            if isinstance(entries, dict) and "focal_length" in entries:
                return read_rectified_json(entries, source)
        if suffix in OPENCV_SUFFIXES:
            return read_opencv(path, baseline_unit)
        text = path.read_text()
    except UnicodeDecodeError:
        raise CalibrationError(f"{source}: not a text file") from None
    if re.search(r"^\s*cam0\s*=", text, re.MULTILINE):
        return read_middlebury(path)
    if re.search(r"^\s*(P_rect_02|P2)\s*:", text, re.MULTILINE):
        return read_kitti(path)
    raise CalibrationError(
        f"{source}: not a known calibration format (OpenCV .yaml/.xml/.json, KITTI P2/P3 or P_rect_02/03, "
        "Middlebury cam0/cam1)"
    )


__all__ = ["OPENCV_SUFFIXES", "read_calibration", "read_rectified_json"]
