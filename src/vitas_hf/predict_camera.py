"""
What `vitas-hf predict` does with a camera: `--calibration` (rectify each pair on the fly, depth from the file's
focal length, baseline and `doffs`), `--lr-check` (`<name>_valid.png`), `--save-ply` / `--max-depth` (`<name>.ply`)
and the checks that warn when a pair looks swapped or unrectified.

The checks match ORB features between the views, a small fraction of a model pass (see docs/camera.md), so they run
by default (`--no-pair-check` turns them off); with `--lr-check` a pair whose left-right check keeps under half the
pixels is warned about too (that check doubles the model's work, so it is not on by default).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import PIL.Image
import torch
from tqdm import tqdm

from .camera import RectifiedCalibration, StereoRectifier, check_rectified
from .confidence import check_min_confidence, confidence_mask
from .outputs import Writer
from .pointcloud import disparity_to_points, write_ply

MIN_KEPT_SHARE = 0.5
"""Under this share of pixels kept by the left-right check, a pair is warned about (swapped or unrectified views)."""


class PredictCamera:
    """
    The camera side of one `vitas-hf predict` run.

    Args:
        rectifier: rectifies each pair with a calibration, whose rectified camera gives depth and points (None: no
            calibration).
        lr_check: the left-right check's threshold in pixels (writes `<name>_valid.png`), or None.
        save_ply: write `<name>.ply` point clouds (needs `rectifier`).
        max_depth: leave points farther than this (metres) out of the point clouds.
        check_pairs: warn about pairs that look swapped or unrectified (an ORB check).
        min_confidence: blank the pixels whose confidence is below this (in [0, 1]) in depth, the point cloud and
            the coloured disparity, as the left-right check's mask does (both together when both are given), or None.
        save_confidence: write `<name>_confidence.png` (8-bit, `round(255 * confidence)`; and `.npy` with
            `--save-npy`).
    """

    def __init__(
        self,
        rectifier: StereoRectifier | None = None,
        lr_check: float | None = None,
        save_ply: bool = False,
        max_depth: float | None = None,
        check_pairs: bool = True,
        min_confidence: float | None = None,
        save_confidence: bool = False,
    ):
        if save_ply and rectifier is None:
            raise ValueError("point clouds need a calibration (the principal point, focal length and baseline)")
        self.min_confidence = None if min_confidence is None else check_min_confidence(min_confidence)
        self.save_confidence = save_confidence
        self.rectifier = rectifier
        self.lr_check = lr_check
        self.save_ply = save_ply
        self.max_depth = max_depth
        self.check_pairs = check_pairs
        self._rectified: RectifiedCalibration | None = None

    @property
    def with_depth(self) -> bool:
        return self.rectifier is not None

    def output_paths(self, name: str, output: Path, first: bool) -> dict[str, Path]:
        """The camera's files for pair `name` (and, for the first pair, the run's `rectified_calibration.json`)."""
        paths = {}
        if self.lr_check is not None:
            paths["valid"] = output / f"{name}_valid.png"
        if self.save_ply:
            paths["ply"] = output / f"{name}.ply"
        if first and self.rectifier is not None and self.rectifier.changes_images:
            paths["rectified_calibration"] = output / "rectified_calibration.json"
        return paths

    def pipeline_options(self) -> dict:
        return {} if self.lr_check is None else {"lr_check": self.lr_check}

    def prepare(self, name: str, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        The pair the model sees: rectified with `--calibration`, checked (warnings on stderr).

        Raises:
            ValueError: the images do not have the calibration's size.
        """
        if self.rectifier is not None:
            left, right = self.rectifier.rectify(left, right, name)
            self._rectified = self.rectifier.rectified_calibration((left.shape[1], left.shape[0]))
        if self.check_pairs:
            self._warn_about(name, left, right)
        return left, right

    def _warn_about(self, name: str, left: np.ndarray, right: np.ndarray) -> None:
        message = check_rectified(left, right).warning(name, calibrated=self.rectifier is not None)
        if message is not None:
            warn(message)

    def complete(self, name: str, result: dict, left: np.ndarray) -> None:
        """
        Adds depth from the calibration (valid pixels only) and the point cloud to one pipeline result; with
        `min_confidence`, blanks the pixels below it (and outside the left-right check's mask) in the depth and the
        coloured disparity too.
        """
        valid = result.get("valid_mask")
        if valid is not None and valid.float().mean() < MIN_KEPT_SHARE:
            warn(
                f"{name}: the left-right check keeps only {100 * valid.float().mean():.0f}% of the pixels; are the "
                "views swapped (--left is the left camera) and rectified?"
            )
        if self.min_confidence is not None:
            valid = confidence_mask(result["confidence"], self.min_confidence, valid)
            colours = np.array(result["disparity"])
            colours[~valid.numpy()] = 0
            result["disparity"] = PIL.Image.fromarray(colours)
            if "depth" in result:  # from --focal-length and --baseline
                result["depth"] = torch.where(valid, result["depth"], 0.0)
        valid = None if valid is None else valid.numpy()
        if self._rectified is None:
            return
        disparity = result["predicted_disparity"].numpy()
        result["depth"] = torch.from_numpy(self._rectified.depth(disparity, valid))
        if self.save_ply:
            colours = left if left.dtype == np.uint8 else (left // 257).astype(np.uint8)
            result["points"] = disparity_to_points(disparity, self._rectified, valid, colours[..., :3], self.max_depth)

    def writers(self, result: dict, paths: dict[str, Path]) -> dict[Path, Writer]:
        """The writers of the camera's files of one result (after [`complete`]), for [`write_files`]."""
        writers = {}
        if "valid" in paths:
            mask = PIL.Image.fromarray(result["valid_mask"].numpy().astype(np.uint8) * 255)
            writers[paths["valid"]] = mask.save
        if "ply" in paths:
            writers[paths["ply"]] = lambda path: write_ply(path, *result["points"])
        if "rectified_calibration" in paths:
            writers[paths["rectified_calibration"]] = self._rectified.save
        return writers


def warn(message: str) -> None:
    tqdm.write(f"warning: {message}", file=sys.stderr)


__all__ = ["MIN_KEPT_SHARE", "PredictCamera", "warn"]
