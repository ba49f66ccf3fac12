"""
Training augmentation for stereo pairs, as in the paper: colour changes, random erasing in the right view, random
rescaling and a random crop (320 x 720 by default).

The defaults are IGEV-Stereo's, which the paper says it follows ("identical to the settings reported in their
publications"): brightness and contrast +-0.4, saturation in [0, 1.4], hue +-0.5/pi of the colour circle, no gamma
change, asymmetric colour (a different change per view) with probability 0.2, one or two erased boxes of 50-100 px
(filled with the right image's mean colour) with probability 0.5, a log2 scale in [-0.2, 0.4] stretched per axis
by up to +-0.2 (log2) with probability 0.8.

Rescaling multiplies the disparities by the horizontal factor. Dense ground truth is interpolated only where every
contributing pixel is valid, and never across a depth edge: where the contributing disparities differ by more than
`DEPTH_JUMP` px, the pixel takes its nearest contributor's value (IGEV-Stereo's augmentation interpolates across edges,
which gives 43% of the pixels of thin structures in rescaled synthetic scenes a disparity between the structure's and
the background's, belonging to neither). Sparse ground truth (KITTI's LiDAR) is never interpolated: each valid point
moves to its new position. No horizontal flip is offered: flipping a pair needs the *right* view's disparity, which
the records do not carry.

All randomness comes from the `numpy.random.Generator` the caller passes, so a seed reproduces a sample exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

_GRAY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R 601 luma, as torchvision's grayscale
DEPTH_JUMP = 1.0  # px: contributing disparities further apart than this are not interpolated, as in `depth_edge_mask`


@dataclass
class StereoSample:
    """
    One decoded stereo pair.

    Attributes:
        left, right: (H, W, 3) RGB images, uint8 or float32 in [0, 255].
        disparity: (H, W) float32 left-view disparity in pixels, 0 where unknown.
        valid: (H, W) bool, True where `disparity` is known.
        noc_valid: (H, W) bool, True on known non-occluded pixels, or None where the dataset has no such mask.
        sparse: whether the ground truth is sparse (LiDAR), which changes how it is rescaled.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    noc_valid: np.ndarray | None = None
    sparse: bool = False

    @property
    def size(self) -> tuple[int, int]:
        """(H, W)."""
        return self.disparity.shape[0], self.disparity.shape[1]


@dataclass(frozen=True)
class ColorJitter:
    """
    Random photometric change of an RGB image in [0, 255]: brightness, contrast, saturation, hue, then gamma.

    Args:
        brightness: the brightness factor is drawn from [1 - brightness, 1 + brightness].
        contrast: the contrast factor is drawn from [1 - contrast, 1 + contrast].
        saturation: range of the saturation factor (0 = grayscale, 1 = unchanged).
        hue: the hue shift is drawn from [-hue, hue], as a fraction of the colour circle (at most 0.5).
        gamma: range of the gamma exponent (1 = unchanged).
    """

    brightness: float = 0.4
    contrast: float = 0.4
    saturation: tuple[float, float] = (0.0, 1.4)
    hue: float = 0.5 / math.pi
    gamma: tuple[float, float] = (1.0, 1.0)

    def sample_factors(self, rng: np.random.Generator) -> tuple[float, float, float, float, float]:
        """(brightness, contrast, saturation, hue shift, gamma) for one image."""
        return (
            rng.uniform(1 - self.brightness, 1 + self.brightness),
            rng.uniform(1 - self.contrast, 1 + self.contrast),
            rng.uniform(*self.saturation),
            rng.uniform(-self.hue, self.hue),
            rng.uniform(*self.gamma),
        )

    @staticmethod
    def apply(image: np.ndarray, factors: tuple[float, float, float, float, float]) -> np.ndarray:
        """The change of `factors` applied to a (H, W, 3) image; returns float32 in [0, 255]."""
        brightness, contrast, saturation, hue, gamma = factors
        image = np.clip(image.astype(np.float32) * brightness, 0, 255)
        mean = float((image @ _GRAY_WEIGHTS).mean())
        image = np.clip((image - mean) * contrast + mean, 0, 255)
        gray = (image @ _GRAY_WEIGHTS)[..., None]
        image = np.clip(gray + (image - gray) * saturation, 0, 255)
        if hue != 0:
            hsv = cv2.cvtColor(image / 255.0, cv2.COLOR_RGB2HSV)  # float input: hue in degrees [0, 360)
            hsv[..., 0] = (hsv[..., 0] + 360.0 * hue) % 360.0
            image = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0, 0, 255)
        if gamma != 1:
            image = 255.0 * (image / 255.0) ** gamma
        return image.astype(np.float32)


@dataclass(frozen=True)
class StereoAugmentation:
    """
    The paper's training augmentation; call it with a [`StereoSample`] and a `numpy.random.Generator`.

    Args:
        crop_size: (height, width) of the random crop; `None` keeps the (rescaled) size.
        color_jitter: the photometric change; `None` turns colour changes off.
        asymmetric_color_prob: probability of drawing a separate colour change for each view.
        scale_range: range of the log2 rescaling factor.
        stretch_prob: probability of stretching each axis by a further log2 factor in [-max_stretch, max_stretch].
        max_stretch: see `stretch_prob`.
        scale_prob: probability of rescaling at all. Images smaller than the crop are always enlarged to fit it.
        erase_prob: probability of erasing boxes in the right image.
        erase_size: range of the erased boxes' side lengths, in pixels.
        max_erased_boxes: at most this many boxes (at least one) when erasing.
    """

    crop_size: tuple[int, int] | None = (320, 720)
    color_jitter: ColorJitter | None = ColorJitter()
    asymmetric_color_prob: float = 0.2
    scale_range: tuple[float, float] = (-0.2, 0.4)
    stretch_prob: float = 0.8
    max_stretch: float = 0.2
    scale_prob: float = 1.0
    erase_prob: float = 0.5
    erase_size: tuple[int, int] = (50, 100)
    max_erased_boxes: int = 2

    def __call__(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        sample = self.change_colors(sample, rng)
        sample = self.erase_boxes(sample, rng)
        sample = self.rescale(sample, rng)
        return self.crop(sample, rng)

    def change_colors(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        if self.color_jitter is None:
            return sample
        left_factors = self.color_jitter.sample_factors(rng)
        asymmetric = rng.random() < self.asymmetric_color_prob
        right_factors = self.color_jitter.sample_factors(rng) if asymmetric else left_factors
        return replace(
            sample,
            left=self.color_jitter.apply(sample.left, left_factors),
            right=self.color_jitter.apply(sample.right, right_factors),
        )

    def erase_boxes(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        """Fills random boxes of the right image with its mean colour (occlusions the network must reason over)."""
        if rng.random() >= self.erase_prob:
            return sample
        right = sample.right.astype(np.float32)  # a copy: the caller's array is left alone
        # in float64: a float32 mean of a white 224 x 512 view is 255.43, which the image processor refuses
        mean_color = right.reshape(-1, 3).mean(0, dtype=np.float64).astype(np.float32)
        height, width = sample.size
        for _ in range(rng.integers(1, self.max_erased_boxes + 1)):
            x, y = rng.integers(0, width), rng.integers(0, height)
            box_width, box_height = rng.integers(self.erase_size[0], self.erase_size[1] + 1, size=2)
            right[y : y + box_height, x : x + box_width] = mean_color
        return replace(sample, right=right)

    def rescale(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        """Random rescaling (disparities scale with the horizontal factor), at least up to the crop size."""
        height, width = sample.size
        scale_y = scale_x = 1.0
        if rng.random() < self.scale_prob:
            scale_y = scale_x = 2.0 ** rng.uniform(*self.scale_range)
            if rng.random() < self.stretch_prob:
                scale_x *= 2.0 ** rng.uniform(-self.max_stretch, self.max_stretch)
                scale_y *= 2.0 ** rng.uniform(-self.max_stretch, self.max_stretch)
        new_height, new_width = round(height * scale_y), round(width * scale_x)
        if self.crop_size is not None:
            new_height, new_width = max(new_height, self.crop_size[0]), max(new_width, self.crop_size[1])
        return resize_sample(sample, (new_height, new_width))

    def crop(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        if self.crop_size is None:
            return sample
        (height, width), (crop_height, crop_width) = sample.size, self.crop_size
        if height < crop_height or width < crop_width:
            raise ValueError(f"cannot crop {crop_height}x{crop_width} from a {height}x{width} sample")
        y, x = rng.integers(0, height - crop_height + 1), rng.integers(0, width - crop_width + 1)
        window = np.s_[y : y + crop_height, x : x + crop_width]
        return replace(
            sample,
            left=sample.left[window],
            right=sample.right[window],
            disparity=sample.disparity[window],
            valid=sample.valid[window],
            noc_valid=None if sample.noc_valid is None else sample.noc_valid[window],
        )


def resize_sample(sample: StereoSample, size: tuple[int, int]) -> StereoSample:
    """
    Resizes a sample to `size` = (H', W'): bilinear images, disparities multiplied by W' / W. Dense ground truth is
    interpolated where all contributing pixels are valid (and becomes invalid elsewhere) and their disparities lie
    within `DEPTH_JUMP` px of each other; across a depth edge a pixel takes its nearest contributor's disparity.
    Sparse ground truth is scattered: each valid point moves to the pixel nearest its new position, nothing is
    interpolated.
    """
    if size == sample.size:
        return sample
    (height, width), (new_height, new_width) = sample.size, size
    scale_x, scale_y = new_width / width, new_height / height

    def resize(image: np.ndarray) -> np.ndarray:
        return cv2.resize(image.astype(np.float32), (new_width, new_height), interpolation=cv2.INTER_LINEAR)

    if sample.sparse:
        disparity, valid, noc_valid = _scatter_sparse(sample, size, scale_x, scale_y)
    else:
        disparity, valid, noc_valid = _resize_dense(sample, size)
        disparity *= scale_x
    return replace(
        sample,
        left=resize(sample.left),
        right=resize(sample.right),
        disparity=disparity,
        valid=valid,
        noc_valid=noc_valid,
    )


def _linear_taps(length: int, new_length: int) -> tuple[np.ndarray, np.ndarray]:
    """The two source indices (2, new_length) along one axis and their weights (2, new_length), as `cv2.INTER_LINEAR`
    samples: pixel centres scale about the corner, and the border pixel repeats beyond the edge."""
    position = np.clip((np.arange(new_length) + 0.5) * (length / new_length) - 0.5, 0, length - 1)
    first = np.floor(position).astype(np.int64)
    weight = (position - first).astype(np.float32)
    return np.stack([first, np.minimum(first + 1, length - 1)]), np.stack([1 - weight, weight])


def _resize_dense(sample: StereoSample, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """
    Bilinear resizing of dense ground truth that neither blends known with unknown pixels nor interpolates across
    depth edges. Returns the disparity (H', W') in source pixels (not yet rescaled), `valid` and `noc_valid`.
    """
    (rows, row_weights), (cols, col_weights) = (
        _linear_taps(sample.size[0], size[0]),
        _linear_taps(sample.size[1], size[1]),
    )
    # The 4 contributors of each output pixel: source rows (H', 1), columns (1, W') and bilinear weights (H', W').
    taps = [
        (rows[i][:, None], cols[j][None, :], row_weights[i][:, None] * col_weights[j][None, :])
        for i in (0, 1)
        for j in (0, 1)
    ]
    values = np.stack([sample.disparity[y, x] for y, x, _ in taps])
    weights = np.stack([w for *_, w in taps])

    def covered(mask: np.ndarray) -> np.ndarray:
        return sum(w * mask[y, x] for y, x, w in taps) > 1 - 1e-4

    valid = covered(sample.valid)
    contributes = weights > 1e-6
    span = np.where(contributes, values, -np.inf).max(0) - np.where(contributes, values, np.inf).min(0)
    nearest = np.take_along_axis(values, weights.argmax(0)[None], 0)[0]
    disparity = np.where(span > DEPTH_JUMP, nearest, (weights * values).sum(0))
    noc_valid = None if sample.noc_valid is None else covered(sample.noc_valid) & valid
    return np.where(valid, disparity, 0).astype(np.float32), valid, noc_valid


def _scatter_sparse(
    sample: StereoSample, size: tuple[int, int], scale_x: float, scale_y: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Moves each valid point to the pixel nearest its new position (pixel centres scale about the corner)."""
    ys, xs = np.nonzero(sample.valid)
    new_ys = np.round((ys + 0.5) * scale_y - 0.5).astype(np.int64)
    new_xs = np.round((xs + 0.5) * scale_x - 0.5).astype(np.int64)
    inside = (new_ys >= 0) & (new_ys < size[0]) & (new_xs >= 0) & (new_xs < size[1])
    # Points that land on the same pixel (when shrinking): the first one in row-major order is kept.
    _, kept = np.unique(new_ys[inside] * size[1] + new_xs[inside], return_index=True)
    ys, xs, new_ys, new_xs = (a[inside][kept] for a in (ys, xs, new_ys, new_xs))
    disparity = np.zeros(size, dtype=np.float32)
    valid = np.zeros(size, dtype=bool)
    disparity[new_ys, new_xs] = sample.disparity[ys, xs] * scale_x
    valid[new_ys, new_xs] = True
    noc_valid = None
    if sample.noc_valid is not None:
        noc_valid = np.zeros(size, dtype=bool)
        noc_valid[new_ys, new_xs] = sample.noc_valid[ys, xs]
    return disparity, valid, noc_valid


__all__ = ["ColorJitter", "StereoAugmentation", "StereoSample", "resize_sample"]
