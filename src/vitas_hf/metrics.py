"""
Stereo matching metrics: end-point error (EPE), D1 and bad-pixel rates, per image and pooled over a split.

Definitions (KITTI devkit, the default):

- `error = |prediction - ground truth|`, in pixels, on *valid* pixels only: the ground truth is finite and
  `0 < gt < max_disparity` (192 in the released code; `None` drops the upper bound), and the optional `valid` mask is
  set. Invalid, NaN and infinite ground truth never counts.
- EPE: the mean error.
- bad-t: the percentage of pixels with `error > t`, for t = 1, 2, 3, 4, 5 (the paper's "PEP" w.r.t. t).
- D1: the percentage of pixels with `error > 3` and `error > 0.05 * gt`.

With `inclusive_thresholds=True` the comparisons are `>=` instead, as in the released ViTAStereo evaluation code
(`error >= t`, and `error >= 3` and `error >= 0.05 * gt` for D1). The two only differ on errors that land exactly on a
threshold.

A NaN or infinite *prediction* on a valid pixel counts as an error: it is a bad pixel for every threshold and for D1,
and it makes the EPE NaN (or inf), so a broken model can never look good.

Every metric is reported over all valid pixels (suffix `_all`) and over the non-occluded ones (`_noc`, only for images
with a non-occlusion mask). "Pooled" metrics count every pixel of the split once (the KITTI benchmark's way); the
`image_mean_` metrics average the per-image values (the way many papers report Middlebury and ETH3D).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .disparity import valid_disparity_mask

REGIONS = ("all", "noc")
DEFAULT_THRESHOLDS = (1.0, 2.0, 3.0, 4.0, 5.0)


def _threshold_name(threshold: float) -> str:
    return f"bad_{threshold:g}".replace(".", "_")


class StereoMetrics:
    r"""
    Accumulates disparity errors image by image and reports them per image and over the whole split.

    Every image is summarised by its *statistics*: for each region (all, noc) the number of valid pixels, the summed
    error, the D1 count and one bad-pixel count per threshold. Statistics add up, so they can be gathered across
    processes ([`~StereoMetrics.add_statistics`]) before [`~StereoMetrics.compute`].

    Args:
        max_disparity (`float`, *optional*, defaults to 192):
            Ground truth at or above this value does not count (the released code's `max_disp`). `None`: no limit.
        thresholds (`Sequence[float]`, *optional*, defaults to `(1, 2, 3, 4, 5)`):
            Error thresholds of the bad-pixel rates, in pixels.
        inclusive_thresholds (`bool`, *optional*, defaults to `False`):
            Count `error >= t` (released code) instead of `error > t` (KITTI devkit).

    Example:

    ```python
    >>> metrics = StereoMetrics()
    >>> per_image = metrics.update(prediction, target, valid, noc_valid)  # (B, H, W) each
    >>> metrics.compute()["d1_all"]
    ```
    """

    def __init__(
        self,
        max_disparity: float | None = 192,
        thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
        inclusive_thresholds: bool = False,
    ):
        self.max_disparity = max_disparity
        self.thresholds = tuple(float(t) for t in thresholds)
        self.inclusive_thresholds = inclusive_thresholds
        self._statistics: list[torch.Tensor] = []

    @property
    def num_statistics(self) -> int:
        """Length of one region's statistics: pixel count, error sum, D1 count, one count per threshold."""
        return 3 + len(self.thresholds)

    def reset(self) -> None:
        self._statistics = []

    def image_statistics(
        self,
        prediction: torch.Tensor,
        target: torch.Tensor,
        valid: torch.Tensor | None = None,
        noc_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """
        The statistics of a batch, one row per image, without accumulating them.

        Args:
            prediction: (B, H, W) or (H, W) predicted disparity.
            target: same shape, ground-truth disparity (0, NaN or inf: unknown).
            valid: optional boolean mask of the same shape, ANDed with the ground-truth validity.
            noc_valid: optional boolean mask of the non-occluded pixels. Without it the `noc` statistics are NaN.

        Returns:
            A float64 tensor (B, 2, num_statistics): region 0 is all valid pixels, region 1 the non-occluded ones.
        """
        if prediction.shape != target.shape:
            raise ValueError(f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} differ in shape")
        if prediction.dim() == 2:
            prediction, target = prediction[None], target[None]
            valid = None if valid is None else valid[None]
            noc_valid = None if noc_valid is None else noc_valid[None]
        prediction, target = prediction.double(), target.double()
        mask = valid_disparity_mask(target, self.max_disparity)
        if valid is not None:
            mask &= valid.bool()
        error = (prediction - target).abs()
        if self.inclusive_thresholds:
            within = {t: error < t for t in self.thresholds}
            d1_within = (error < 3) | (error < 0.05 * target)
        else:
            within = {t: error <= t for t in self.thresholds}
            d1_within = (error <= 3) | (error <= 0.05 * target)
        # `within` is False for NaN errors, so NaN predictions are counted as bad pixels.
        per_pixel = [torch.ones_like(error), error, (~d1_within).double()]
        per_pixel += [(~within[t]).double() for t in self.thresholds]
        per_pixel = torch.stack(per_pixel, dim=1)  # (B, num_statistics, H, W)

        def summed(region: torch.Tensor) -> torch.Tensor:
            region = region[:, None].expand_as(per_pixel)
            return torch.where(region, per_pixel, torch.zeros_like(per_pixel)).flatten(2).sum(-1)

        noc = summed(mask & noc_valid.bool()) if noc_valid is not None else torch.full_like(summed(mask), torch.nan)
        return torch.stack([summed(mask), noc], dim=1)

    def update(
        self,
        prediction: torch.Tensor,
        target: torch.Tensor,
        valid: torch.Tensor | None = None,
        noc_valid: torch.Tensor | None = None,
    ) -> list[dict[str, float]]:
        """Adds a batch (shapes as in [`~StereoMetrics.image_statistics`]); returns the metrics of each image."""
        statistics = self.image_statistics(prediction, target, valid, noc_valid)
        self.add_statistics(statistics)
        return [self.metrics_from_statistics(image) for image in statistics]

    def add_statistics(self, statistics: torch.Tensor) -> None:
        """Adds precomputed statistics (B, 2, num_statistics), e.g. gathered from other processes."""
        expected = (2, self.num_statistics)
        if statistics.dim() != 3 or tuple(statistics.shape[1:]) != expected:
            raise ValueError(f"statistics must have shape (B, {expected[0]}, {expected[1]}), got {statistics.shape}")
        self._statistics.append(statistics.detach().double().cpu())

    def metrics_from_statistics(self, statistics: torch.Tensor) -> dict[str, float]:
        """
        EPE (px), D1 and bad-t (%) per region from summed statistics (2, num_statistics). A region without valid
        pixels (or without a mask) gives NaN.
        """
        names = ["epe", "d1"] + [_threshold_name(t) for t in self.thresholds]
        metrics = {}
        for region, (count, error_sum, *bad_counts) in zip(REGIONS, statistics.tolist(), strict=True):
            has_pixels = count > 0  # False for NaN: the image has no mask for this region
            values = [error_sum / count] + [100.0 * bad / count for bad in bad_counts] if has_pixels else None
            for index, name in enumerate(names):
                metrics[f"{name}_{region}"] = values[index] if has_pixels else float("nan")
        return metrics

    def compute(self) -> dict[str, float]:
        """
        The split's metrics: pooled over all pixels (`epe_all`, `d1_all`, `bad_3_noc`, ...), the mean of the
        per-image metrics (`image_mean_epe_all`, ...; images without valid pixels in a region are left out of that
        region's mean), and `num_images`.
        """
        if not self._statistics:
            raise ValueError("StereoMetrics.compute() called before any update()")
        statistics = torch.cat(self._statistics)
        pooled = statistics.clone()
        pooled[:, 1] = torch.nan_to_num(pooled[:, 1], nan=0.0)  # images without a noc mask add nothing to noc
        metrics = self.metrics_from_statistics(pooled.sum(0))
        per_image = [self.metrics_from_statistics(image) for image in statistics]
        for name in list(metrics):
            values = torch.tensor([image[name] for image in per_image], dtype=torch.float64)
            counted = statistics[:, REGIONS.index(name.rsplit("_", 1)[1]), 0] > 0
            metrics[f"image_mean_{name}"] = values[counted].mean().item() if counted.any() else float("nan")
        metrics["num_images"] = len(statistics)
        return metrics


__all__ = ["DEFAULT_THRESHOLDS", "StereoMetrics"]
