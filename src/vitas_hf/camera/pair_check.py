"""
[`check_rectified`] measures, from ORB matches, whether a pair looks rectified and in the right order ([`PairCheck`]).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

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


__all__ = ["MAX_CHECK_SIZE", "MIN_MATCHES", "ORB_FEATURES", "PairCheck", "check_rectified"]
