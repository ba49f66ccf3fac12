"""
[`check_rectified`] measures, from ORB matches, whether a pair looks rectified, in the right order and made of two
different views ([`PairCheck`]). It never raises on a pair it cannot check (too small, blank, of a pixel type it does
not read): it says why in [`PairCheck.reason`], and [`PairCheck.warning`] gives the line to print.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

ORB_FEATURES = 3000
MIN_MATCHES = 30
MAX_CHECK_SIZE = 1280
"""Pairs are checked at most this large along their longer side (offsets are scaled back to the full size)."""
MIN_CHECK_SIZE = 64
"""ORB finds no feature within 31 px of an edge (its `edgeThreshold`): views smaller than this each way are not checked."""
STILL_OFFSET = 0.5
IDENTICAL_SHARE = 0.5
"""A pair with more than this share of its matches within `STILL_OFFSET` px of the same position in both views is
(nearly) identical: the same image twice, or two images of a scene with no parallax; either way, no depth."""

PairOutcome = Literal["rectified", "not_rectified", "swapped", "identical", "inconclusive"]


@dataclass(frozen=True)
class PairCheck:
    """
    What ORB matches between the views say about a pair (pixels at the pair's full size).

    Attributes:
        matches: matches kept by RANSAC on the fundamental matrix (in an inconclusive check, as many as were found).
        vertical_offset: median |y_left - y_right| of those matches (0 for a rectified pair).
        negative_share: the share of them with x_left - x_right below -1 px (near 0 for a rectified pair in the
            right order; most of them when the views are swapped). Only a rectified pair's is telling: turning a
            camera shifts the matches sideways.
        still_share: the share of them within 0.5 px of the same position in both views (0 for a stereo pair; near 1
            for the same image twice, re-encoded or with noise).
        identical: whether the two views are equal pixel for pixel (then nothing is matched).
        reason: why the check could not decide (None when it could), e.g. `"the views are 48x32 px; ORB needs at
            least 64 px each way"`.
    """

    matches: int = 0
    vertical_offset: float = 0.0
    negative_share: float = 0.0
    still_share: float = 0.0
    identical: bool = False
    reason: str | None = None

    @property
    def outcome(self) -> PairOutcome:
        """
        `"identical"` (equal, or most matches still), `"inconclusive"` (see `reason`), `"not_rectified"` (median
        vertical offset over 1 px), `"swapped"` (rectified, most matches to the right in the right view) or
        `"rectified"` (nothing to warn about).
        """
        if self.identical or self.still_share > IDENTICAL_SHARE:
            return "identical"
        if self.reason is not None:
            return "inconclusive"
        if self.vertical_offset > 1.0:
            return "not_rectified"
        return "swapped" if self.negative_share > 0.5 else "rectified"

    @property
    def conclusive(self) -> bool:
        return self.outcome != "inconclusive"

    @property
    def rectified(self) -> bool:
        """False only for a pair the check found unrectified (an inconclusive check does not say it is not)."""
        return self.outcome != "not_rectified"

    @property
    def swapped(self) -> bool:
        return self.outcome == "swapped"

    def warning(self, name: str, calibrated: bool = False) -> str | None:
        """
        The one-line warning about pair `name` (None for a pair that looks right). `calibrated` says whether the
        pair was rectified with a calibration: then an unrectified result blames the calibration.
        """
        outcome = self.outcome
        if outcome == "identical":
            if self.identical:
                return f"{name}: the left and right images are identical (no depth); give the two cameras' views"
            return (
                f"{name}: the left and right images are nearly identical ({100 * self.still_share:.0f}% of "
                f"{self.matches} ORB matches at the same position: no parallax, no depth); give the two cameras' views"
            )
        if outcome == "inconclusive":
            return f"{name}: cannot check the pair: {self.reason}"
        if outcome == "not_rectified":
            remedy = "the calibration may not be this rig's" if calibrated else "pass --calibration FILE to rectify it"
            return (
                f"{name}: the pair does not look rectified (median vertical offset {self.vertical_offset:.1f} px over "
                f"{self.matches} ORB matches, more than 1 px); {remedy}"
            )
        if outcome == "swapped":
            return (
                f"{name}: the views look swapped ({100 * self.negative_share:.0f}% of {self.matches} ORB matches lie "
                "to the right in the right view); swap --left and --right"
            )
        return None


def _size(image: np.ndarray) -> str:
    return f"{image.shape[1]}x{image.shape[0]}" if image.ndim >= 2 else f"shape {image.shape}"


def _unreadable(image: np.ndarray) -> str | None:
    """Why `_gray_pair` cannot read `image` (None when it can)."""
    if image.dtype not in (np.uint8, np.uint16) and not np.issubdtype(image.dtype, np.floating):
        return f"pixel type {image.dtype} (the check reads 8-bit, 16-bit and float images)"
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        return f"an image of shape {image.shape} (the check reads (H, W) and (H, W, 1, 3 or 4) images)"
    return None


def _gray_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    The views as (H, W) uint8 gray. 16-bit views are scaled by one factor from their common maximum (so 10- and
    12-bit data keep their contrast), float views from [0, 1].
    """
    if left.dtype == np.uint16:
        scale = 255.0 / max(int(left.max()), int(right.max()), 1)
    else:
        scale = 1.0 if left.dtype == np.uint8 else 255.0
    views = []
    for view in (left, right):
        if view.dtype != np.uint8:
            view = np.clip(np.nan_to_num(view * scale), 0, 255).astype(np.uint8)
        if view.ndim == 3 and view.shape[2] == 1:
            view = view[..., 0]
        elif view.ndim == 3:
            view = cv2.cvtColor(np.ascontiguousarray(view[..., :3]), cv2.COLOR_RGB2GRAY)
        views.append(view)
    return views[0], views[1]


def check_rectified(left: np.ndarray, right: np.ndarray) -> PairCheck:
    """
    ORB features matched between the views (mutual best, Hamming), RANSAC on the fundamental matrix (1 px), then
    the median vertical offset, the share of negative horizontal offsets and the share of still matches of the
    inliers; see [`PairCheck`]. Pairs larger than 1280 px along their longer side are checked shrunk to it.

    Views equal pixel for pixel are `identical`; views of different sizes, smaller than 64 px, of another pixel type
    than uint8, uint16 or float, or with too few matches give an inconclusive check with its `reason`.
    """
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.dtype != right.dtype:
        return PairCheck(reason=f"the views differ ({_size(left)} {left.dtype} and {_size(right)} {right.dtype})")
    if np.array_equal(left, right):
        return PairCheck(identical=True)
    unreadable = _unreadable(left)
    if unreadable is not None:
        return PairCheck(reason=unreadable)
    height, width = left.shape[:2]
    scale = min(1.0, MAX_CHECK_SIZE / max(height, width))
    size = (round(width * scale), round(height * scale))
    if min(size) < MIN_CHECK_SIZE:
        shrunk = f" ({size[0]}x{size[1]} shrunk for the check)" if scale < 1 else ""
        return PairCheck(
            reason=f"the views are {width}x{height} px{shrunk}; ORB needs at least {MIN_CHECK_SIZE} px each way"
        )
    left, right = _gray_pair(left, right)
    if scale < 1:
        left, right = (cv2.resize(view, size, interpolation=cv2.INTER_AREA) for view in (left, right))
    orb = cv2.ORB_create(nfeatures=ORB_FEATURES)
    (left_points, left_descriptors), (right_points, right_descriptors) = (
        orb.detectAndCompute(view, None) for view in (left, right)
    )
    featureless = [view for view, found in (("left", left_descriptors), ("right", right_descriptors)) if found is None]
    if featureless:
        views = "either view" if len(featureless) == 2 else f"the {featureless[0]} view"
        return PairCheck(reason=f"no ORB features in {views} (blank, without texture or too small?)")
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(left_descriptors, right_descriptors)
    if len(matches) < MIN_MATCHES:
        return PairCheck(
            len(matches), reason=f"only {len(matches)} ORB matches between the views ({MIN_MATCHES} needed)"
        )
    first = np.float32([left_points[match.queryIdx].pt for match in matches])
    second = np.float32([right_points[match.trainIdx].pt for match in matches])
    _, inliers = cv2.findFundamentalMat(first, second, cv2.FM_RANSAC, 1.0, 0.999)
    inliers = np.zeros(len(matches), bool) if inliers is None else inliers.ravel().astype(bool)
    kept = int(inliers.sum())
    if kept < MIN_MATCHES:
        return PairCheck(
            kept, reason=f"only {kept} of {len(matches)} ORB matches fit one epipolar geometry ({MIN_MATCHES} needed)"
        )
    offsets = (first[inliers] - second[inliers]) / scale
    return PairCheck(
        kept,
        float(np.median(np.abs(offsets[:, 1]))),
        float(np.mean(offsets[:, 0] < -1.0)),
        float(np.mean(np.all(np.abs(offsets) <= STILL_OFFSET, axis=1))),
    )


__all__ = [
    "IDENTICAL_SHARE",
    "MAX_CHECK_SIZE",
    "MIN_CHECK_SIZE",
    "MIN_MATCHES",
    "ORB_FEATURES",
    "STILL_OFFSET",
    "PairCheck",
    "PairOutcome",
    "check_rectified",
]
