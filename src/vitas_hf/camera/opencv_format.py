"""
OpenCV's `stereoCalibrate` results as `cv2.FileStorage` (or PyYAML) writes them (`.yaml`, `.yml`, `.xml`, `.json`):
the camera matrices `K1`, `K2` (or `M1`, `M2`, or `cameraMatrix1`, `cameraMatrix2`), the distortions `D1`, `D2` (or
`distCoeffs1`, `distCoeffs2`), `R` (3x3, or a Rodrigues vector) and `T`, optionally `image_size` / `imageSize`
(width, height; enforced) and `baseline_unit` (`m` or `mm`, the unit of `T`; `baseline_unit=` overrides it, and one
of them is required: `T` is in whatever unit the calibration pattern was measured in).

In one file, or in two: OpenCV's `stereo_calib` sample writes `intrinsics.yml` (`M1`, `D1`, `M2`, `D2`) and
`extrinsics.yml` (`R`, `T`, `R1`, `R2`, `P1`, `P2`, `Q`; the rectification is redone here from `R` and `T`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2

from .calibration import BASELINE_UNITS, CalibrationError, StereoCalibration
from .entries import array_entry

OPENCV_KEYS = {
    "K1": ("K1", "M1", "cameraMatrix1"),
    "D1": ("D1", "distCoeffs1"),
    "K2": ("K2", "M2", "cameraMatrix2"),
    "D2": ("D2", "distCoeffs2"),
    "R": ("R",),
    "T": ("T",),
}
"""The entries of a rig, by the name used in messages: the names OpenCV's samples and tutorials save them under."""


def is_opencv_tree(tree: Mapping[str, Any]) -> bool:
    """Whether a file's entries name a camera matrix the OpenCV way (`K1`, `M1`, `cameraMatrix1`, ...)."""
    return any(key in tree for aliases in (OPENCV_KEYS["K1"], OPENCV_KEYS["K2"]) for key in aliases)


def rig_from_opencv_tree(tree: Mapping[str, Any], source: str, baseline_unit: str | None) -> StereoCalibration:
    """The rig of a file's entries ([`OPENCV_KEYS`]); `baseline_unit` overrides the file's `baseline_unit`."""
    entries = {name: array_entry(tree, aliases, source) for name, aliases in OPENCV_KEYS.items()}
    size = array_entry(tree, ("image_size", "imageSize"), source, optional=True)
    rotation, translation = entries["R"], entries["T"]
    if rotation.size == 3:  # a Rodrigues vector
        rotation = cv2.Rodrigues(rotation.reshape(3, 1))[0]
    file_unit = tree.get("baseline_unit")
    unit = baseline_unit or (None if file_unit is None else str(file_unit))
    if unit is None:
        raise CalibrationError(
            f"{source}: the unit of T is not stated; pass --baseline-unit m or mm (or add baseline_unit to the file)"
        )
    if unit not in BASELINE_UNITS:
        raise CalibrationError(f"{source}: baseline_unit must be one of {', '.join(BASELINE_UNITS)}, got {unit!r}")
    if size is not None and size.size != 2:
        raise CalibrationError(f"{source}: image_size must be (width, height), got {size.tolist()}")
    for key, matrix in (("K1", entries["K1"]), ("K2", entries["K2"]), ("R", rotation)):
        if matrix.size != 9:
            raise CalibrationError(f"{source}: {key} must be a 3x3 matrix, got {matrix.size} values")
    if translation.size != 3:
        raise CalibrationError(f"{source}: T must have 3 values, got {translation.size}")
    return StereoCalibration(
        entries["K1"].reshape(3, 3),
        entries["D1"],
        entries["K2"].reshape(3, 3),
        entries["D2"],
        rotation.reshape(3, 3),
        translation.reshape(3) * BASELINE_UNITS[unit],
        None if size is None else tuple(int(value) for value in size.reshape(2)),
        source,
    )


def merge_trees(first: Mapping[str, Any], second: Mapping[str, Any], sources: tuple[str, str]) -> dict[str, Any]:
    """
    The entries of a calibration saved in two files (`intrinsics.yml` and `extrinsics.yml`), in either order.

    Raises:
        CalibrationError: an entry in both files (`"intrinsics.yml and extrinsics.yml both have R"`).
    """
    shared = sorted(set(first) & set(second))
    if shared:
        raise CalibrationError(f"{sources[0]} and {sources[1]} both have {', '.join(shared)}; give each entry once")
    return {**first, **second}


__all__ = ["OPENCV_KEYS", "is_opencv_tree", "merge_trees", "rig_from_opencv_tree"]
