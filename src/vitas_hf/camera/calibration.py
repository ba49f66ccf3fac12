"""
A calibrated stereo rig and the rectified camera pair that turns disparity into depth.

[`StereoCalibration`] is a rig as OpenCV's `stereoCalibrate` gives it (K1, D1, K2, D2, R, T; what the calibration
files describe, see [`~vitas_hf.camera.formats.read_calibration`]); [`RectifiedCalibration`] the rectified pair in
which disparity is measured: focal length, principal point, baseline, `doffs` and `Q`, in the rectified left camera's
frame (x right, y down, z forward, metres).

Plausibility: a baseline outside [`PLAUSIBLE_BASELINE`] (1 mm to 10 m) and a principal point outside the image are
not refused (microscopes, aerial rigs and cropped images have them) but warned about with a [`CalibrationWarning`]
through Python's `warnings` ([`warn_about_baseline`], [`warn_about_principal_points`]); a baseline unit that
contradicts the one a format defines is refused ([`check_defined_unit`]).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..disparity import disparity_to_depth
from ..errors import CalibrationError, CalibrationWarning

BASELINE_UNITS = {"m": 1.0, "mm": 1e-3}
"""Units of a calibration's translation, in metres."""
DISTORTION_SIZES = (0, 4, 5, 8, 12, 14)
"""The numbers of distortion coefficients OpenCV's models have (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]])."""
RECTIFIED_TOLERANCE = 1e-6
"""Relative tolerance under which a rig counts as rectified already (no distortion, R = I, T along x, same f, cy)."""


PLAUSIBLE_BASELINE = (1e-3, 10.0)
"""The baselines, in metres, of the stereo rigs one meets (a phone's 1 cm to a long-range rig's few metres): outside
them a calibration is warned about (a translation in mm read as m, or in m read as mm, lands there)."""


@dataclass(frozen=True)
class StereoCalibration:
    """
    A calibrated stereo rig, as OpenCV's `stereoCalibrate` gives it.

    Attributes:
        left_matrix, right_matrix: (3, 3) camera matrices `K1`, `K2` in pixels.
        left_distortion, right_distortion: OpenCV distortion coefficients `D1`, `D2` (k1, k2, p1, p2[, k3, ...]).
        rotation: (3, 3) `R`, from left-camera to right-camera coordinates (`x_right = R @ x_left + T`).
        translation: (3,) `T` in metres; a right camera to the right of the left one has `T[0] < 0`.
        image_size: (width, height) the calibration is for, or None (any size).
        source: the file it was read from, for messages.
    """

    left_matrix: np.ndarray
    left_distortion: np.ndarray
    right_matrix: np.ndarray
    right_distortion: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    image_size: tuple[int, int] | None = None
    source: str = "calibration"

    def __post_init__(self):
        for name, key in (("left_matrix", "K1"), ("right_matrix", "K2"), ("rotation", "R")):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3, 3) or not np.isfinite(value).all():
                raise CalibrationError(f"{self.source}: {key} must be a finite 3x3 matrix, got shape {value.shape}")
            object.__setattr__(self, name, value)
        for name, key in (("left_distortion", "D1"), ("right_distortion", "D2"), ("translation", "T")):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if not np.isfinite(value).all() or (key == "T" and value.size != 3):
                raise CalibrationError(f"{self.source}: {key} must be finite{' with 3 values' if key == 'T' else ''}")
            if key != "T" and value.size not in DISTORTION_SIZES:
                raise CalibrationError(
                    f"{self.source}: {key} has {value.size} coefficients; OpenCV's distortion models have 4, 5, 8, "
                    "12 or 14 (or none)"
                )
            object.__setattr__(self, name, value)
        for key, matrix in (("K1", self.left_matrix), ("K2", self.right_matrix)):
            if not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
                raise CalibrationError(f"{self.source}: {key} has a focal length that is not positive")
        determinant = float(np.linalg.det(self.rotation))
        if abs(determinant - 1) > 1e-3 or not np.allclose(self.rotation @ self.rotation.T, np.eye(3), atol=1e-3):
            raise CalibrationError(
                f"{self.source}: R is not a rotation (det {determinant:.4g}; a rotation is orthonormal with det 1)"
            )
        baseline = float(np.linalg.norm(self.translation))
        if not baseline > 0:
            raise CalibrationError(f"{self.source}: T is zero: the two cameras have no baseline")
        if abs(self.translation[0]) < max(abs(self.translation[1]), abs(self.translation[2])):
            raise CalibrationError(
                f"{self.source}: T = {self.translation.tolist()} is not mostly horizontal; only side-by-side rigs "
                "are supported"
            )
        if self.translation[0] > 0:
            raise CalibrationError(
                f"{self.source}: T[0] > 0 puts the right camera to the left of the left one; swap the cameras "
                "(K1/D1 with K2/D2) or the views"
            )
        if self.image_size is not None:
            width, height = (int(value) for value in self.image_size)
            if width <= 0 or height <= 0:
                raise CalibrationError(f"{self.source}: image_size must be positive, got {self.image_size}")
            object.__setattr__(self, "image_size", (width, height))

    @property
    def principal_points(self) -> dict[str, tuple[float, float]]:
        """The (cx, cy) of each camera, by name (`"left"`, `"right"`), in pixels of its unrectified image."""
        return {
            name: (float(matrix[0, 2]), float(matrix[1, 2]))
            for name, matrix in (("left", self.left_matrix), ("right", self.right_matrix))
        }

    @property
    def is_rectified(self) -> bool:
        """Whether images of this rig are rectified already: no distortion, R = I, T along x, same f and cy."""
        left, right = self.left_matrix, self.right_matrix
        scale = left[0, 0]
        return bool(
            not self.left_distortion.any()
            and not self.right_distortion.any()
            and np.allclose(self.rotation, np.eye(3), rtol=0, atol=RECTIFIED_TOLERANCE)
            and np.allclose(self.translation[1:], 0, rtol=0, atol=RECTIFIED_TOLERANCE * abs(self.translation[0]))
            and np.allclose(left[[0, 1, 1], [0, 1, 2]], right[[0, 1, 1], [0, 1, 2]], rtol=RECTIFIED_TOLERANCE)
            and abs(left[0, 0] - left[1, 1]) <= RECTIFIED_TOLERANCE * scale
            and left[0, 1] == 0
            and right[0, 1] == 0
        )


@dataclass(frozen=True)
class RectifiedCalibration:
    """
    The rectified camera pair in which disparity is measured: depth `Z = focal_length * baseline / (d + doffs)`.

    Attributes:
        focal_length: focal length in pixels (the same along x and y, in both views).
        cx, cy: the left view's principal point in pixels.
        baseline: distance between the camera centres in metres.
        doffs: the right view's principal point x minus the left's, in pixels (Middlebury's `doffs`; 0 for rigs
            rectified by OpenCV here).
        image_size: (width, height), or None when the calibration is for any size.
        source: where it came from, for messages.
    """

    focal_length: float
    cx: float
    cy: float
    baseline: float
    doffs: float = 0.0
    image_size: tuple[int, int] | None = None
    source: str = field(default="calibration", compare=False)

    def __post_init__(self):
        values = (self.focal_length, self.cx, self.cy, self.baseline, self.doffs)
        if not all(math.isfinite(value) for value in values):
            raise CalibrationError(f"{self.source}: the rectified camera has a value that is not finite: {values}")
        if not self.focal_length > 0:
            raise CalibrationError(f"{self.source}: the focal length must be positive, got {self.focal_length}")
        if not self.baseline > 0:
            raise CalibrationError(f"{self.source}: the baseline must be positive, got {self.baseline}")

    @property
    def principal_points(self) -> dict[str, tuple[float, float]]:
        """The (cx, cy) of each rectified camera, by name (`"left"`, `"right"`: cx + doffs), in pixels."""
        return {"left": (self.cx, self.cy), "right": (self.cx + self.doffs, self.cy)}

    @property
    def Q(self) -> np.ndarray:  # noqa: N802 (OpenCV's name)
        """(4, 4) float64 reprojection matrix (`cv2.stereoRectify`'s): `Q @ [x, y, d, 1]` is the homogeneous point."""
        return np.array(
            [
                [1.0, 0.0, 0.0, -self.cx],
                [0.0, 1.0, 0.0, -self.cy],
                [0.0, 0.0, 0.0, self.focal_length],
                [0.0, 0.0, 1.0 / self.baseline, self.doffs / self.baseline],
            ]
        )

    def depth(self, disparity: np.ndarray, valid_mask: np.ndarray | None = None) -> np.ndarray:
        """
        Depth in metres of a (H, W) disparity map in pixels: `f * B / (d + doffs)` ([`disparity_to_depth`]); 0 where
        the disparity is not valid (not finite and positive) or `d + doffs` is not positive, or outside `valid_mask`.
        """
        depth = disparity_to_depth(
            np.asarray(disparity, dtype=np.float64), self.focal_length, self.baseline, self.doffs
        )
        if valid_mask is not None:
            valid_mask = np.asarray(valid_mask, dtype=bool)
            if valid_mask.shape != depth.shape:
                raise ValueError(f"valid_mask has shape {valid_mask.shape}, the disparity {depth.shape}")
            depth = np.where(valid_mask, depth, 0.0)
        return depth.astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "frame": "rectified left camera (x right, y down, z forward), metres",
            "focal_length": self.focal_length,
            "cx": self.cx,
            "cy": self.cy,
            "baseline": self.baseline,
            "doffs": self.doffs,
            "image_size": None if self.image_size is None else list(self.image_size),
            "Q": self.Q.tolist(),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Writes the camera as JSON (`rectified_calibration.json`): f, cx, cy, baseline, doffs, image size, Q."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def check_defined_unit(baseline_unit: str | None, defined: str, what: str, source: str) -> None:
    """
    Refuses a `baseline_unit` other than the one a format defines (`defined`, for `what`, e.g. "a Middlebury
    calib.txt's baseline"), since a file in that format is in it; None or the same unit passes.

    Raises:
        CalibrationError: `"calib.txt: a Middlebury calib.txt's baseline is in mm by its format's definition;
            baseline_unit 'm' contradicts it (convert the file to mm, or leave the unit out)"`.
    """
    if baseline_unit is not None and baseline_unit != defined:
        raise CalibrationError(
            f"{source}: {what} is in {defined} by its format's definition; baseline_unit {baseline_unit!r} "
            f"contradicts it (convert the file to {defined}, or leave the unit out)"
        )


def warn_about_baseline(calibration: StereoCalibration | RectifiedCalibration) -> None:
    """A [`CalibrationWarning`] when the rig's baseline is outside [`PLAUSIBLE_BASELINE`]."""
    if isinstance(calibration, StereoCalibration):
        baseline = float(np.linalg.norm(calibration.translation))
    else:
        baseline = calibration.baseline
    low, high = PLAUSIBLE_BASELINE
    if not low <= baseline <= high:
        warnings.warn(
            f"{calibration.source}: the baseline is {baseline:.6g} m, outside the {low * 1000:g} mm to {high:g} m "
            "of stereo rigs; check the unit of the file's baseline or translation",
            CalibrationWarning,
            stacklevel=2,
        )


def warn_about_principal_points(calibration: StereoCalibration | RectifiedCalibration, size: tuple[int, int]) -> None:
    """
    A [`CalibrationWarning`] for each camera whose principal point lies outside images of `size` (width, height):
    the sign of a calibration made for another image size, when the file does not say which size it is for.
    """
    width, height = size
    for name, (cx, cy) in calibration.principal_points.items():
        if not (0 <= cx <= width and 0 <= cy <= height):
            warnings.warn(
                f"{calibration.source}: the {name} camera's principal point ({cx:.1f}, {cy:.1f}) lies outside the "
                f"{width}x{height} image; is the calibration for images of this size?",
                CalibrationWarning,
                stacklevel=2,
            )


__all__ = [
    "BASELINE_UNITS",
    "DISTORTION_SIZES",
    "PLAUSIBLE_BASELINE",
    "RECTIFIED_TOLERANCE",
    "CalibrationError",
    "CalibrationWarning",
    "RectifiedCalibration",
    "StereoCalibration",
    "check_defined_unit",
    "warn_about_baseline",
    "warn_about_principal_points",
]
