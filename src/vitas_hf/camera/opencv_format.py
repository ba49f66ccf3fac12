"""
OpenCV's `stereoCalibrate` results saved with `cv2.FileStorage` (`.yaml`, `.yml`, `.xml`, `.json`): `K1` (or `M1`),
`D1`, `K2` (or `M2`), `D2`, `R`, `T`, optionally `image_size` (width, height) and `baseline_unit` (`m` or `mm`, the
unit of `T`; or give `baseline_unit=`).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .calibration import BASELINE_UNITS, CalibrationError, StereoCalibration


def _file_storage_matrix(node: cv2.FileNode) -> np.ndarray:
    """A FileStorage node as an array: an `opencv-matrix`, a number, or a (nested) sequence of numbers."""
    if node.isSeq():
        return np.array([_file_storage_matrix(node.at(index)) for index in range(node.size())], dtype=np.float64)
    if node.isReal() or node.isInt():
        return np.array(node.real(), dtype=np.float64)
    matrix = node.mat()
    if matrix is None:
        raise ValueError("not a matrix or a list of numbers")
    return np.asarray(matrix, dtype=np.float64)


def read_opencv(path: Path, baseline_unit: str | None) -> StereoCalibration:
    """An OpenCV FileStorage file; `baseline_unit` overrides the file's `baseline_unit` entry."""
    source = str(path)
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error:
        storage = None
    if storage is None or not storage.isOpened():
        raise CalibrationError(f"{source}: not a readable OpenCV FileStorage file (YAML, XML or JSON)")
    try:

        def read(*keys: str, optional: bool = False) -> np.ndarray | None:
            for key in keys:
                node = storage.getNode(key)
                if not node.empty() and not node.isNone():
                    try:
                        return _file_storage_matrix(node)
                    except (ValueError, cv2.error) as error:
                        raise CalibrationError(f"{source}: {key} is malformed ({error})") from None
            if optional:
                return None
            raise CalibrationError(f"{source}: no {' or '.join(keys)} entry")

        matrices = {key: read(*aliases) for key, aliases in (("K1", ("K1", "M1")), ("K2", ("K2", "M2")))}
        distortions = {key: read(key) for key in ("D1", "D2")}
        rotation, translation = read("R"), read("T")
        size = read("image_size", "imageSize", optional=True)
        unit_node = storage.getNode("baseline_unit")
        file_unit = None if unit_node.empty() or unit_node.isNone() else unit_node.string()
    finally:
        storage.release()

    if rotation.size == 3:  # a Rodrigues vector
        rotation = cv2.Rodrigues(rotation.reshape(3, 1))[0]
    unit = baseline_unit or file_unit
    if unit is None:
        raise CalibrationError(
            f"{source}: the unit of T is not stated; pass --baseline-unit m or mm (or add baseline_unit to the file)"
        )
    if unit not in BASELINE_UNITS:
        raise CalibrationError(f"{source}: baseline_unit must be one of {', '.join(BASELINE_UNITS)}, got {unit!r}")
    if size is not None and size.size != 2:
        raise CalibrationError(f"{source}: image_size must be (width, height), got {size.tolist()}")
    for key, matrix in (*matrices.items(), ("R", rotation)):
        if matrix.size != 9:
            raise CalibrationError(f"{source}: {key} must be a 3x3 matrix, got {matrix.size} values")
    if translation.size != 3:
        raise CalibrationError(f"{source}: T must have 3 values, got {translation.size}")
    return StereoCalibration(
        matrices["K1"].reshape(3, 3),
        distortions["D1"],
        matrices["K2"].reshape(3, 3),
        distortions["D2"],
        rotation.reshape(3, 3),
        translation.reshape(3) * BASELINE_UNITS[unit],
        None if size is None else tuple(int(value) for value in size.reshape(2)),
        source,
    )


__all__ = ["read_opencv"]
