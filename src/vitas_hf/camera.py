"""
Stereo cameras: calibration files, rectification, and the rectified camera that turns disparity into depth.

A [`StereoCalibration`] is read by [`read_calibration`] from

- OpenCV's `stereoCalibrate` results saved with `cv2.FileStorage` (`.yaml`, `.yml`, `.xml`, `.json`): `K1` (or
  `M1`), `D1`, `K2` (or `M2`), `D2`, `R`, `T`, optionally `image_size` (width, height) and `baseline_unit` (`m` or
  `mm`, the unit of `T`; or give `baseline_unit=`);
- KITTI: the raw recordings' `calib_cam_to_cam.txt` (and KITTI 2015's `calib_cam_to_cam/*.txt`), from `P_rect_02`,
  `P_rect_03` and `S_rect_02`, and the stereo benchmarks' `calib/*.txt`, from `P2` and `P3` (both describe the
  rectified colour cameras);
- Middlebury `calib.txt`: `cam0`, `cam1`, `doffs`, `baseline` (millimetres), `width`, `height`;
- the `rectified_calibration.json` that [`RectifiedCalibration.save`] writes.

[`StereoRectifier`] rectifies pairs of an unrectified rig with OpenCV (`stereoRectify`, `initUndistortRectifyMap`,
`remap`; the maps are computed once per image size) and gives the [`RectifiedCalibration`] of its output: focal
length, principal point, baseline, `doffs` and `Q`, in the rectified left camera's frame (x right, y down, z forward,
metres). [`check_rectified`] measures, from ORB matches, whether a pair looks rectified and in the right order.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .disparity import disparity_to_depth

BASELINE_UNITS = {"m": 1.0, "mm": 1e-3}
"""Units of a calibration's translation, in metres."""
OPENCV_SUFFIXES = (".yaml", ".yml", ".xml", ".json")
RECTIFIED_TOLERANCE = 1e-6
"""Relative tolerance under which a rig counts as rectified already (no distortion, R = I, T along x, same f, cy)."""


class CalibrationError(ValueError):
    """A calibration file that cannot be read or describes no usable stereo rig; the message names file and key."""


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
            depth = np.where(np.asarray(valid_mask, dtype=bool), depth, 0.0)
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


# Reading calibration files ------------------------------------------------------------------------------------------


def _numbers(text: str, source: str, key: str, count: int | None = None) -> np.ndarray:
    try:
        values = np.array([float(value) for value in re.split(r"[\s,;\[\]]+", text.strip()) if value], np.float64)
    except ValueError:
        raise CalibrationError(f"{source}: {key} is malformed (not numbers): {text.strip()[:60]!r}") from None
    if count is not None and values.size != count:
        raise CalibrationError(f"{source}: {key} needs {count} numbers, got {values.size}")
    return values


def _key_values(path: Path, separator: str) -> dict[str, str]:
    entries = {}
    for line in path.read_text().splitlines():
        key, found, value = line.partition(separator)
        if found:
            entries[key.strip()] = value
    return entries


def _entry(entries: dict[str, str], key: str, source: str, count: int | None = None) -> np.ndarray:
    if key not in entries:
        raise CalibrationError(f"{source}: no {key} entry")
    return _numbers(entries[key], source, key, count)


def _from_rectified_projections(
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


def _read_kitti(path: Path, source: str) -> StereoCalibration:
    entries = _key_values(path, ":")
    if "P_rect_02" in entries:
        size = (
            tuple(int(value) for value in _entry(entries, "S_rect_02", source, 2)) if "S_rect_02" in entries else None
        )
        keys = ("P_rect_02", "P_rect_03")
    else:
        size, keys = None, ("P2", "P3")
    left, right = (_entry(entries, key, source, 12) for key in keys)
    return _from_rectified_projections(left, right, keys, size, source)


def _read_middlebury(path: Path, source: str) -> StereoCalibration:
    entries = _key_values(path, "=")
    left, right = (_entry(entries, key, source, 9).reshape(3, 3) for key in ("cam0", "cam1"))
    baseline = _entry(entries, "baseline", source, 1)[0] * BASELINE_UNITS["mm"]
    doffs = _entry(entries, "doffs", source, 1)[0]
    if not math.isclose(right[0, 2] - left[0, 2], doffs, rel_tol=1e-3, abs_tol=1e-3):
        raise CalibrationError(
            f"{source}: doffs = {doffs} but cam1's cx - cam0's cx = {right[0, 2] - left[0, 2]:.6g}; they must agree"
        )
    if ("width" in entries) != ("height" in entries):
        raise CalibrationError(f"{source}: give both width and height, or neither")
    size = None
    if "width" in entries:
        size = (int(_entry(entries, "width", source, 1)[0]), int(_entry(entries, "height", source, 1)[0]))
    if baseline == 0:
        raise CalibrationError(f"{source}: baseline is zero")
    return StereoCalibration(
        left, np.zeros(5), right, np.zeros(5), np.eye(3), np.array([-baseline, 0, 0]), size, source
    )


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


def _read_opencv(path: Path, source: str, baseline_unit: str | None) -> StereoCalibration:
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


def _read_rectified_json(entries: dict, source: str) -> RectifiedCalibration:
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
                return _read_rectified_json(entries, source)
        if suffix in OPENCV_SUFFIXES:
            return _read_opencv(path, source, baseline_unit)
        text = path.read_text()
    except UnicodeDecodeError:
        raise CalibrationError(f"{source}: not a text file") from None
    if re.search(r"^\s*cam0\s*=", text, re.MULTILINE):
        return _read_middlebury(path, source)
    if re.search(r"^\s*(P_rect_02|P2)\s*:", text, re.MULTILINE):
        return _read_kitti(path, source)
    raise CalibrationError(
        f"{source}: not a known calibration format (OpenCV .yaml/.xml/.json, KITTI P2/P3 or P_rect_02/03, "
        "Middlebury cam0/cam1)"
    )


# Rectification ------------------------------------------------------------------------------------------------------


class StereoRectifier:
    """
    Rectifies the pairs of a calibrated rig with OpenCV, computing the remap tables once per image size.

    ```python
    >>> rectifier = StereoRectifier(read_calibration("stereo.yaml", baseline_unit="mm"))
    >>> left, right = rectifier.rectify(left, right)  # (H, W, 3) uint8 each, rectified
    >>> rectifier.rectified_calibration((width, height)).save("rectified_calibration.json")
    ```

    A rig whose images are rectified already (KITTI, Middlebury, `rectified_calibration.json`) passes pairs through
    unchanged. `alpha` is `cv2.stereoRectify`'s: 0 (default) keeps only pixels seen in both unrectified views (no
    black borders, which would give the model false matches), 1 keeps every source pixel.
    """

    def __init__(self, calibration: StereoCalibration | RectifiedCalibration, alpha: float = 0.0):
        self.calibration = calibration
        self.alpha = alpha
        self._rectified: dict[tuple[int, int], tuple[RectifiedCalibration, dict | None]] = {}

    @property
    def changes_images(self) -> bool:
        """Whether `rectify` resamples images (False for rigs rectified already)."""
        return isinstance(self.calibration, StereoCalibration) and not self.calibration.is_rectified

    def _check_size(self, size: tuple[int, int], what: str) -> None:
        expected = self.calibration.image_size
        if expected is not None and tuple(expected) != tuple(size):
            raise CalibrationError(
                f"{self.calibration.source} is for {expected[0]}x{expected[1]} images but {what} is "
                f"{size[0]}x{size[1]}"
            )

    def _prepare(self, size: tuple[int, int], what: str) -> tuple[RectifiedCalibration, dict | None]:
        """
        The rectified camera for images of `size` and, per view (0 left, 1 right), what rectifies it: the camera
        matrix, distortion, rectifying rotation, rectified projection and the two remap tables (None for a rig that
        is rectified already).
        """
        if size in self._rectified:
            return self._rectified[size]
        self._check_size(size, what)
        calibration = self.calibration
        if isinstance(calibration, RectifiedCalibration):
            prepared = (calibration, None)
        elif calibration.is_rectified:
            left, right = calibration.left_matrix, calibration.right_matrix
            rectified = RectifiedCalibration(
                float(left[0, 0]),
                float(left[0, 2]),
                float(left[1, 2]),
                float(-calibration.translation[0]),
                float(right[0, 2] - left[0, 2]),
                size,
                calibration.source,
            )
            prepared = (rectified, None)
        else:
            prepared = self._stereo_rectify(size)
        self._rectified[size] = prepared
        return prepared

    def _stereo_rectify(self, size: tuple[int, int]) -> tuple[RectifiedCalibration, dict]:
        calibration = self.calibration
        k1, d1, k2, d2 = (
            calibration.left_matrix,
            calibration.left_distortion,
            calibration.right_matrix,
            calibration.right_distortion,
        )
        r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(
            k1, d1, k2, d2, size, calibration.rotation, calibration.translation.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha,
        )  # fmt: skip
        focal_length = float(p1[0, 0])
        baseline = float(-p2[0, 3] / p2[0, 0])
        if abs(p2[1, 3]) > 1e-9 * abs(p2[0, 3]):
            raise CalibrationError(f"{calibration.source}: the rig rectifies vertically; only side-by-side rigs work")
        rectified = RectifiedCalibration(
            focal_length, float(p1[0, 2]), float(p1[1, 2]), baseline, float(p2[0, 2] - p1[0, 2]), size,
            calibration.source,
        )  # fmt: skip
        views = {
            view: (*camera, *cv2.initUndistortRectifyMap(*camera, size, cv2.CV_32FC1))
            for view, camera in enumerate(((k1, d1, r1, p1), (k2, d2, r2, p2)))
        }
        return rectified, views

    def rectified_calibration(self, size: tuple[int, int]) -> RectifiedCalibration:
        """The rectified camera of images of `size` (width, height)."""
        return self._prepare(tuple(size), f"a {size[0]}x{size[1]} image")[0]

    def rectify(self, left: np.ndarray, right: np.ndarray, what: str = "the pair") -> tuple[np.ndarray, np.ndarray]:
        """
        Rectifies one pair of (H, W) or (H, W, C) images of the same size (bilinear; pixels that fall outside the
        source are 0). `what` names the pair in errors.
        """
        if left.shape[:2] != right.shape[:2]:
            raise CalibrationError(f"{what}: the views differ in size ({left.shape[:2]} and {right.shape[:2]})")
        _, views = self._prepare((left.shape[1], left.shape[0]), what)
        if views is None:
            return left, right
        return tuple(
            cv2.remap(image, *views[view][4:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            for view, image in enumerate((left, right))
        )

    def rectify_points(self, points: np.ndarray, size: tuple[int, int], view: int) -> np.ndarray:
        """
        Where pixels (N, 2) of view `view` (0 left, 1 right) of an unrectified pair of `size` (width, height) land in
        the rectified view, (N, 2) float64.
        """
        _, views = self._prepare(tuple(size), f"a {size[0]}x{size[1]} image")
        points = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
        if views is None:
            return points.reshape(-1, 2)
        matrix, distortion, rotation, projection = views[view][:4]
        return cv2.undistortPoints(points, matrix, distortion, R=rotation, P=projection).reshape(-1, 2)


# Checking a pair ----------------------------------------------------------------------------------------------------

ORB_FEATURES = 3000
MIN_MATCHES = 30
MAX_CHECK_SIZE = 1280
"""Pairs are checked at most this large along their longer side (offsets are scaled back to the full size)."""


@dataclass(frozen=True)
class PairCheck:
    """
    What ORB matches between the views say about a pair (pixels at the pair's full size).

    Attributes:
        matches: matches kept by RANSAC on the fundamental matrix.
        vertical_offset: median |y_left - y_right| of those matches (0 for a rectified pair).
        negative_share: the share of them with x_left - x_right below -1 px (near 0 for a rectified pair in the
            right order; most of them when the views are swapped). Only a rectified pair's is telling: turning a
            camera shifts the matches sideways.
    """

    matches: int
    vertical_offset: float
    negative_share: float

    @property
    def conclusive(self) -> bool:
        return self.matches >= MIN_MATCHES

    @property
    def rectified(self) -> bool:
        return not self.conclusive or self.vertical_offset <= 1.0

    @property
    def swapped(self) -> bool:
        return self.conclusive and self.rectified and self.negative_share > 0.5


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = (image / 257 if image.dtype == np.uint16 else np.clip(image * 255, 0, 255)).astype(np.uint8)
    return cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def check_rectified(left: np.ndarray, right: np.ndarray) -> PairCheck:
    """
    ORB features matched between the views (mutual best, Hamming), RANSAC on the fundamental matrix (1 px), then
    the median vertical offset and the share of negative horizontal offsets of the inliers; see [`PairCheck`].
    Pairs larger than 1280 px along their longer side are checked shrunk to it.
    """
    left, right = _gray(left), _gray(right)
    scale = min(1.0, MAX_CHECK_SIZE / max(left.shape))
    if scale < 1:
        size = (round(left.shape[1] * scale), round(left.shape[0] * scale))
        left, right = (cv2.resize(view, size, interpolation=cv2.INTER_AREA) for view in (left, right))
    orb = cv2.ORB_create(nfeatures=ORB_FEATURES)
    (left_points, left_descriptors), (right_points, right_descriptors) = (
        orb.detectAndCompute(view, None) for view in (left, right)
    )
    if left_descriptors is None or right_descriptors is None:
        return PairCheck(0, 0.0, 0.0)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(left_descriptors, right_descriptors)
    if len(matches) < MIN_MATCHES:
        return PairCheck(len(matches), 0.0, 0.0)
    first = np.float32([left_points[match.queryIdx].pt for match in matches])
    second = np.float32([right_points[match.trainIdx].pt for match in matches])
    _, inliers = cv2.findFundamentalMat(first, second, cv2.FM_RANSAC, 1.0, 0.999)
    if inliers is None:
        return PairCheck(0, 0.0, 0.0)
    inliers = inliers.ravel().astype(bool)
    offsets = (first[inliers] - second[inliers]) / scale
    return PairCheck(
        int(inliers.sum()),
        float(np.median(np.abs(offsets[:, 1]))) if inliers.any() else 0.0,
        float(np.mean(offsets[:, 0] < -1.0)) if inliers.any() else 0.0,
    )


__all__ = [
    "CalibrationError",
    "PairCheck",
    "RectifiedCalibration",
    "StereoCalibration",
    "StereoRectifier",
    "check_rectified",
    "read_calibration",
]
