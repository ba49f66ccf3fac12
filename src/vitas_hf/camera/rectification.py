"""
[`StereoRectifier`] rectifies pairs of an unrectified rig with OpenCV (`stereoRectify`, `initUndistortRectifyMap`,
`remap`; the maps are computed once per image size) and gives the [`RectifiedCalibration`] of its output. A
calibration's image size, where it has one, is enforced; where it has none, a principal point outside the images
warns ([`~vitas_hf.camera.calibration.warn_about_principal_points`]), once per image size.
"""

from __future__ import annotations

import cv2
import numpy as np

from .calibration import CalibrationError, RectifiedCalibration, StereoCalibration, warn_about_principal_points


class StereoRectifier:
    """
    Rectifies the pairs of a calibrated rig with OpenCV, computing the remap tables once per image size.

    ```python
    >>> rectifier = StereoRectifier(read_calibration("stereo.yaml", baseline_unit="mm"))
    >>> left, right = rectifier.rectify(left, right)  # each (H, W, 3) uint8 (or as given), rectified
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
        warn_about_principal_points(self.calibration, size)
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
        source are 0), keeping each view's dtype (uint8, uint16, float32) and shape: a 16-bit grayscale pair stays
        one. `what` names the pair in errors.
        """
        if left.shape[:2] != right.shape[:2]:
            raise CalibrationError(f"{what}: the views differ in size ({left.shape[:2]} and {right.shape[:2]})")
        _, views = self._prepare((left.shape[1], left.shape[0]), what)
        if views is None:
            return left, right
        return tuple(
            cv2.remap(image, *views[view][4:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).reshape(image.shape)
            for view, image in enumerate((left, right))
        )  # remap returns (H, W) for (H, W, 1)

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


__all__ = ["StereoRectifier"]
