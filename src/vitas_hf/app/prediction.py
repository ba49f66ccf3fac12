"""
What the app does with one request, without Gradio: read the pair (or split a side-by-side image), rectify it with
a calibration, run the `stereo-matching` pipeline, and write the downloads and the 3D view's file into a folder.

The UI calls [`predict_pair`] with the request's [`PairInputs`] and [`AppOptions`] and shows its [`AppResult`]; every
input it refuses raises an [`~vitas_hf.errors.InputError`] whose one-line message names the file by its name.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import PIL.Image
import torch

from ..camera import RectifiedCalibration, StereoRectifier, check_rectified, disparity_to_points, read_calibration
from ..camera.pointcloud import write_ply
from ..confidence import confidence_to_uint8
from ..data.io import read_image
from ..errors import CalibrationError, ImageFileError, ImagePairingError
from ..outputs import output_paths, prediction_writers, write_files
from ..visualization import DEFAULT_COLORMAP, add_color_bar, colorize_disparity, disparity_scale
from .model3d import MAX_VIEW_POINTS, view_points, write_points_glb

APP_MAX_SIZE = 512
"""Pairs whose longer side is larger are predicted shrunk to it (the disparity comes back at the input's size): the
shipped model takes about 80 s on the full 741 x 500 Motorcycle pair on a busy 2-core CPU, well under half that at 512."""
INVALID_TINT = (255, 0, 255)
"""The colour that marks the pixels the left-right check rejects, over the left view."""

Progress = Callable[[float, str], Any]
"""Called with the share done (0 to 1) and what runs now; Gradio's `gr.Progress` is one."""


@dataclass(frozen=True)
class PairInputs:
    """
    The files of one request: `left` and `right`, or one `side_by_side` image (left half the left view); a
    `calibration` (and its second file `calibration_right`) as `vitas-hf predict --calibration` reads it.
    """

    left: Path | None = None
    right: Path | None = None
    side_by_side: Path | None = None
    calibration: Path | None = None
    calibration_right: Path | None = None


@dataclass(frozen=True)
class AppOptions:
    """
    The options of one request.

    Attributes:
        num_iterations: the back end's refinement iterations (None: the model's `eval_iterations`), or `"auto"`: stop
            when the update has converged (the model's default tolerance).
        dtype: the compute dtype, `"auto"` or a name of [`~vitas_hf.hardware.DTYPE_NAMES`].
        lr_check: the left-right check's threshold in pixels (the validity mask; doubles the model's work), or None.
        max_size: shrink pairs whose longer side is larger (the disparity comes back at the input's size), or None
            for the full size; [`APP_MAX_SIZE`] by default.
        focal_length, baseline: the rectified camera (pixels, metres) without a calibration file, or None.
        baseline_unit, kitti_cameras: how to read the calibration (see [`~vitas_hf.camera.read_calibration`]).
        max_view_points: the 3D view shows at most this many points.
        colormap: the colour scale of the disparity and depth pictures.
    """

    num_iterations: int | str | None = None
    dtype: str = "auto"
    lr_check: float | None = None
    max_size: int | None = APP_MAX_SIZE
    focal_length: float | None = None
    baseline: float | None = None
    baseline_unit: str | None = None
    kitti_cameras: str | None = None
    max_view_points: int = MAX_VIEW_POINTS
    colormap: str = DEFAULT_COLORMAP

    def pipeline_kwargs(self) -> dict[str, Any]:
        """The pipeline's keyword arguments."""
        kwargs = {"dtype": self.dtype, "colormap": self.colormap}
        names = ("num_iterations", "lr_check", "max_size")
        return kwargs | {name: getattr(self, name) for name in names if getattr(self, name) is not None}


@dataclass
class AppResult:
    """
    What one request gives the page.

    Attributes:
        disparity: the coloured disparity with its colour bar.
        validity: the left view with the pixels the left-right check rejects tinted, or None without the check.
        confidence: the model's confidence as grey, bright where it is high ([`~vitas_hf.confidence`]: 255 x
            confidence in [0, 1]).
        depth: the coloured depth in metres with its colour bar, or None without a camera.
        files: the written files by kind: `"pfm"`, `"kitti"` (16-bit PNG), `"color"`, `"ply"`, `"glb"` (the 3D
            view's) and, with a camera, `"depth_pfm"`.
        seconds: the model's time.
        num_iterations: the refinement iterations used (with `"auto"`, the steps the pair took).
        camera: where the camera came from, for the summary.
        warnings: one-line warnings about the pair (it looks swapped or unrectified).
    """

    disparity: PIL.Image.Image
    validity: PIL.Image.Image | None
    confidence: PIL.Image.Image
    depth: PIL.Image.Image | None
    files: dict[str, Path]
    seconds: float
    num_iterations: int
    camera: str
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line: the time, the iterations and the camera."""
        return f"{self.seconds:.1f} s, {self.num_iterations} iterations; camera: {self.camera}"

    @property
    def downloads(self) -> list[Path]:
        """The files offered for download."""
        return [path for kind, path in self.files.items() if kind != "glb"]


def _read(path: Path, what: str) -> np.ndarray:
    """A view as (H, W, 3) uint8 RGB; refuses it naming the file by its name (not the server's path)."""
    try:
        return read_image(path)
    except ImageFileError as error:
        raise ImageFileError(str(error).replace(str(path), path.name) + f" (the {what})") from None


def read_views(inputs: PairInputs) -> tuple[np.ndarray, np.ndarray, str]:
    """
    The two views, (H, W, 3) uint8 each, and the pair's name (the left file's stem).

    Raises:
        ImagePairingError: no pair given, or a side-by-side image beside a left or right one.
        ImageFileError: a view that cannot be read, or views of different sizes.
    """
    if inputs.side_by_side is not None:
        if inputs.left is not None or inputs.right is not None:
            raise ImagePairingError("give a left and a right image or one side-by-side image, not both")
        image = _read(inputs.side_by_side, "side-by-side image")
        half = image.shape[1] // 2
        return image[:, :half], image[:, image.shape[1] - half :], inputs.side_by_side.stem
    if inputs.left is None or inputs.right is None:
        missing = "left" if inputs.left is None else "right"
        raise ImagePairingError(
            f"the {missing} image is missing: give a left and a right image (or a side-by-side one)"
        )
    left, right = _read(inputs.left, "left image"), _read(inputs.right, "right image")
    if left.shape != right.shape:
        raise ImageFileError(
            f"the views differ in size: {inputs.left.name} is {left.shape[1]}x{left.shape[0]}, "
            f"{inputs.right.name} is {right.shape[1]}x{right.shape[0]}"
        )
    return left, right, inputs.left.stem


def read_camera(inputs: PairInputs, options: AppOptions, size: tuple[int, int]) -> StereoRectifier | None:
    """
    The rectifier of the request's camera for views of `size` (width, height): its calibration file, or a rectified
    camera of `focal_length` and `baseline` with the principal point at the centre; None without either.

    Raises:
        CalibrationError: a calibration that cannot be read (named by its file name), or both kinds of camera.
    """
    if inputs.calibration is not None and options.focal_length is not None:
        raise CalibrationError("give a calibration file or a focal length and a baseline, not both")
    if inputs.calibration is not None:
        try:  # the one call that reads the user's file: its OSError or ValueError is the file's problem
            calibration = read_calibration(
                inputs.calibration, options.baseline_unit, inputs.calibration_right, options.kitti_cameras
            )
        except (OSError, ValueError) as error:
            message = str(error)
            for path in (inputs.calibration, inputs.calibration_right):
                message = message if path is None else message.replace(str(path), path.name)
            raise CalibrationError(" ".join(message.split())) from None
        return StereoRectifier(calibration)
    if (options.focal_length is None) != (options.baseline is None):
        raise CalibrationError("depth needs both the focal length (pixels) and the baseline (metres)")
    if options.focal_length is None:
        return None
    centre = (size[0] / 2, size[1] / 2)
    return StereoRectifier(
        RectifiedCalibration(options.focal_length, *centre, options.baseline, 0.0, size, "focal length and baseline")
    )


def assumed_camera(size: tuple[int, int]) -> RectifiedCalibration:
    """
    The camera a pair without one is shown in 3D with: focal length the image's width, principal point its centre,
    baseline 1 (so the points are in units of the unknown baseline, the shape right up to scale).
    """
    return RectifiedCalibration(float(size[0]), size[0] / 2, size[1] / 2, 1.0, 0.0, size, "assumed")


def validity_overlay(left: np.ndarray, valid: np.ndarray) -> PIL.Image.Image:
    """The left view with the pixels outside `valid` (H, W) tinted [`INVALID_TINT`] at half strength."""
    shown = left.astype(np.float32)
    shown[~valid] = 0.5 * shown[~valid] + 0.5 * np.array(INVALID_TINT, dtype=np.float32)
    return PIL.Image.fromarray(shown.round().astype(np.uint8))


def predict_pair(
    stereo, inputs: PairInputs, options: AppOptions, folder: Path, progress: Progress | None = None
) -> AppResult:
    """
    Predicts one pair and writes its files into `folder` (which must exist): `<name>_disp.pfm`, `<name>_disp.png`
    (KITTI 16-bit), `<name>_color.png`, `<name>.ply` (every point), `<name>_view.glb` (the 3D view's points) and,
    with a camera, `<name>_depth.pfm`.

    Args:
        stereo: a `stereo-matching` pipeline (see [`~vitas_hf.predict.load_pipeline`]).
        progress: told the share done as the request runs.

    Raises:
        InputError: an input that cannot be used (one line, naming the file by its name).
    """
    report = progress or (lambda share, what: None)
    report(0.0, "reading the pair")
    left, right, name = read_views(inputs)
    size = (left.shape[1], left.shape[0])
    rectifier = read_camera(inputs, options, size)
    if rectifier is not None:
        report(0.05, "rectifying")
        left, right = rectifier.rectify(left, right, "the pair")
        camera = rectifier.rectified_calibration(size)
    else:
        camera = assumed_camera(size)
    message = check_rectified(left, right).warning(name, calibrated=rectifier is not None and rectifier.changes_images)
    warnings = [] if message is None else [message]

    report(0.1, "predicting disparity")
    start = time.perf_counter()
    result = stereo((left, right), **options.pipeline_kwargs())
    seconds = time.perf_counter() - start

    report(0.8, "writing the files")
    disparity = result["predicted_disparity"].numpy()
    valid = result["valid_mask"].numpy() if "valid_mask" in result else None
    scale = disparity_scale(disparity)  # the top of the pipeline's colour scale for `result["disparity"]`
    paths = output_paths(name, folder, save_npy=False, with_depth=rectifier is not None)
    depth_picture = None
    if rectifier is not None:
        depth = camera.depth(disparity, valid)
        result["depth"] = torch.from_numpy(depth)
        depth_scale = disparity_scale(depth)
        depth_picture = add_color_bar(
            colorize_disparity(depth, depth_scale, options.colormap), depth_scale, options.colormap, "m"
        )
    points, colors = disparity_to_points(disparity, camera, valid, left)
    shown_points, shown_colors = view_points(points, colors, options.max_view_points)
    paths |= {"ply": folder / f"{name}.ply", "glb": folder / f"{name}_view.glb"}
    writers = prediction_writers(result, paths) | {
        paths["ply"]: lambda path: write_ply(path, points, colors),
        paths["glb"]: lambda path: write_points_glb(path, shown_points, shown_colors),
    }
    write_files(writers)
    report(1.0, "done")
    used = result.get("iterations_used")  # with "auto": the steps the pair took
    fixed = options.num_iterations if isinstance(options.num_iterations, int) else stereo.model.config.eval_iterations
    num_iterations = fixed if used is None else int(used)
    where = Path(camera.source).name if rectifier is not None else "none given; 3D points in units of the baseline"
    return AppResult(
        disparity=add_color_bar(result["disparity"], scale, options.colormap, "px"),
        validity=None if valid is None else validity_overlay(left, valid),
        confidence=PIL.Image.fromarray(confidence_to_uint8(result["confidence"])),
        depth=depth_picture,
        files=paths,
        seconds=seconds,
        num_iterations=num_iterations,
        camera=where,
        warnings=warnings,
    )


__all__ = [
    "APP_MAX_SIZE",
    "INVALID_TINT",
    "AppOptions",
    "AppResult",
    "PairInputs",
    "Progress",
    "assumed_camera",
    "predict_pair",
    "read_camera",
    "read_views",
    "validity_overlay",
]
