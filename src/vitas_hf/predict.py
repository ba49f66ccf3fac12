"""
Predict disparity (and depth) for stereo pairs with a ViTAStereo model and write it to files: the library side of
`vitas-hf predict` ([`~vitas_hf.commands.predict`]).

Per pair `<name>`, the output folder gets `<name>_color.png` (colourised disparity), `<name>_disp.png` (KITTI 16-bit
PNG, disparity x 256, 0 where not positive), `<name>_disp.pfm` (float32), with `save_npy` also `<name>_disp.npy`, and
with a camera (focal length and baseline, or a calibration) also `<name>_depth.pfm` (metres; and `.npy`); the
camera's own files are [`~vitas_hf.predict_camera.PredictCamera`]'s. A benchmark submission writes its server's files
instead ([`~vitas_hf.submission`]). Under several processes each process runs its share of the pairs
([`~vitas_hf.processes`]). An unreadable pair, or one that does not fit in memory, is reported and skipped.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm
from transformers import AutoModel, pipeline

from . import hardware
from .camera import CalibrationError
from .data.io import read_image
from .errors import ImageFileError, InputError, ModelFileError
from .memory import InsufficientMemoryError
from .outputs import completed, listing, output_paths, prediction_writers, remove_partial_outputs, write_files
from .pairs import StereoPairFiles
from .predict_camera import PredictCamera
from .processes import PredictSummary, share_of
from .shipped_model import SHIPPED_MODEL, SHIPPED_MODEL_NAME, shipped_model_path
from .submission import write_submission_files, write_submission_zip
from .visualization import DEFAULT_COLORMAP
from .warm_start import DEFAULT_SCENE_CUT


@dataclass(frozen=True)
class PredictOptions:
    """
    The options of every pass of a run.

    Attributes:
        num_iterations: the back end's refinement iterations (None: the model's `eval_iterations`), or `"auto"`:
            each pair stops when its update has converged.
        tolerance: with `"auto"`, the update size (full-resolution pixels) under which a pair stops (None: the
            model's default).
        warm_start: video only: each frame starts from the previous frame's disparity
            ([`~vitas_hf.warm_start.VideoWarmStart`]), frames one at a time.
        scene_cut: with `warm_start`, the first update (pixels) above which a frame is predicted again cold.
        max_size, resize_scale: shrink pairs whose longer side is larger / resize pairs by this factor.
        coarse_to_fine: predict each pair at this scale first and warm-start the full-size pass from it (the
            pipeline's `coarse_to_fine`).
        focal_length, baseline: the camera (pixels, metres) for depth, or None.
        max_disparity: the top of the colour scale (None: the 99th percentile).
        memory_limit: GiB a forward pass may need (None: the memory available at that time).
        dtype: the compute dtype, `"auto"` or a name of [`~vitas_hf.hardware.DTYPE_NAMES`].
        colormap: the colour scale.
        batch_size: pairs per forward pass.
    """

    num_iterations: int | str | None = None
    tolerance: float | None = None
    warm_start: bool = False
    scene_cut: float = DEFAULT_SCENE_CUT
    max_size: int | None = None
    resize_scale: float | None = None
    coarse_to_fine: float | None = None
    focal_length: float | None = None
    baseline: float | None = None
    max_disparity: float | None = None
    memory_limit: float | None = None
    dtype: str = "auto"
    colormap: str = DEFAULT_COLORMAP
    batch_size: int = 1

    def pipeline_kwargs(self, camera: PredictCamera) -> dict[str, Any]:
        """The pipeline's keyword arguments for every pass of this run."""
        names = (
            "num_iterations",
            "tolerance",
            "max_size",
            "resize_scale",
            "coarse_to_fine",
            "focal_length",
            "baseline",
            "max_disparity",
        )
        kwargs = {name: getattr(self, name) for name in names if getattr(self, name) is not None}
        if self.memory_limit is not None:
            kwargs["memory_limit"] = self.memory_limit * 2**30
        return kwargs | camera.pipeline_options() | {"dtype": self.dtype, "colormap": self.colormap}


def prediction_files(
    output: Path, save_npy: bool, with_depth: bool, camera: PredictCamera
) -> Callable[[str, int], dict[str, Path]]:
    """The files of pair (or frame) number `index`, `name`, by kind: [`output_paths`] and the camera's."""

    def files(name: str, index: int) -> dict[str, Path]:
        paths = output_paths(name, output, save_npy, with_depth, with_confidence=camera.save_confidence)
        return paths | camera.output_paths(name, output, first=index == 0)

    return files


def write_outputs(result: dict, paths: dict[str, Path], camera: PredictCamera) -> None:
    """
    Writes one completed pipeline result (see [`PredictCamera.complete`]), the prediction's and the camera's files,
    whole or not at all.

    Raises:
        OSError: a file cannot be written (see [`~vitas_hf.outputs.write_files`]).
    """
    write_files(prediction_writers(result, paths) | camera.writers(result, paths))


def load_pair(pair: StereoPairFiles) -> tuple[np.ndarray, np.ndarray]:
    """
    The two views, (H, W, 3) uint8 RGB each.

    Raises:
        ImageFileError: a view cannot be read, or the views differ in size.
    """
    left, right = read_image(pair.left), read_image(pair.right)
    if left.shape != right.shape:
        raise ImageFileError(
            f"{pair.left} is {left.shape[0]}x{left.shape[1]} but {pair.right} is {right.shape[0]}x{right.shape[1]}"
        )
    return left, right


def share_pairs(
    outputs: dict[StereoPairFiles, dict[str, Path]], skip_existing: bool, state: Any | None = None
) -> tuple[dict[StereoPairFiles, dict[str, Path]], int]:
    """
    This process's pairs to run (all of them on one process) and how many pairs the run skips: with
    `skip_existing`, those whose files are all there. The temporary files of a killed run are removed first, and
    under several processes (Accelerate's `state`) every process has planned before any writes.
    """
    done = completed(outputs) if skip_existing else []
    if state is None or state.is_main_process:
        remove_partial_outputs(outputs)
    if state is not None:
        state.wait_for_everyone()
    mine = share_of(state, [pair for pair in outputs if pair not in done])
    return {pair: outputs[pair] for pair in mine}, len(done)


def load_pipeline(
    model: str, device: str | None = None, dtype: str = "auto", compile: bool = False, state: Any | None = None
):
    """
    The `stereo-matching` pipeline of the model folder (or Hub id) `model` on `device` (by default, under several
    processes, the process's own device), its repeated blocks compiled with `compile`; with `dtype` `"auto"` it
    prints the dtype it picks (on the main process).

    Raises:
        ModelFileError: the model cannot be loaded (the message says why).
    """
    try:
        # Loaded here, not by the pipeline: its loader would wrap the error (e.g. a truncated weights file, named by
        # from_pretrained) in a listing of each class it tried, with their tracebacks.
        loaded = AutoModel.from_pretrained(model)
        device = device if device is not None or state is None else state.device
        stereo = pipeline("stereo-matching", model=loaded, image_processor=model, device=device)
    except (OSError, ValueError) as error:
        where = "" if Path(model).exists() else " (no such local folder; Hub ids need a network connection)"
        raise ModelFileError(f"cannot load a model from {model}{where}: {error}") from None
    if dtype == "auto" and (state is None or state.is_main_process):
        print(hardware.describe_auto_dtype(stereo.device))
    if compile:
        stereo.model.compile_repeated_blocks()
    return stereo


def run_pairs(
    stereo,
    outputs: dict[StereoPairFiles, dict[str, Path]],
    camera: PredictCamera,
    options: PredictOptions,
    submission: str | None = None,
    show_progress: bool = True,
) -> tuple[list[str], list[int]]:
    """
    Predicts and writes every pair, `options.batch_size` at a time (a `submission`'s files for benchmark
    `submission`); returns the names of the pairs that failed, and the refinement iterations each written pair used
    where the model stopped them itself (`num_iterations="auto"`; else none).
    """
    kwargs = options.pipeline_kwargs(camera)
    pairs, failed, iterations = list(outputs), [], []
    with tqdm(total=len(pairs), desc="predict", unit="pair", disable=not show_progress) as progress:
        for start in range(0, len(pairs), options.batch_size):
            batch, views = [], []
            for pair in pairs[start : start + options.batch_size]:
                try:
                    views.append(camera.prepare(pair.name, *load_pair(pair)))
                    batch.append(pair)
                except (InputError, CalibrationError) as error:  # unreadable images, or not the calibration's size
                    failed.append(pair.name)
                    tqdm.write(f"failed {pair.name}: {error}", file=sys.stderr)
                    progress.update()
            if not batch:
                continue
            batch_start = time.perf_counter()
            try:
                results = stereo(views, batch_size=len(batch), **kwargs)
            except InsufficientMemoryError as error:
                failed.extend(pair.name for pair in batch)
                tqdm.write(f"failed {listing([pair.name for pair in batch])}: {error}", file=sys.stderr)
                progress.update(len(batch))
                continue
            seconds = (time.perf_counter() - batch_start) / len(batch)  # a submission's time per pair
            for pair, (left, _), result in zip(batch, views, results, strict=True):
                camera.complete(pair.name, result, left)
                try:
                    if submission is not None:
                        disparity = result["predicted_disparity"].numpy()
                        write_submission_files(submission, disparity, seconds, outputs[pair])
                    else:
                        write_outputs(result, outputs[pair], camera)
                except OSError as error:  # a full disk, a folder made read-only: the pairs left would fail alike
                    rest = [other.name for other in pairs[pairs.index(pair) :] if other.name not in failed]
                    failed.extend(rest)
                    tqdm.write(
                        f"failed {pair.name}: {error}; stopped, {len(rest)} pair(s) not written", file=sys.stderr
                    )
                    return failed, iterations
                if result.get("iterations_used") is not None:
                    iterations.append(int(result["iterations_used"]))
            progress.update(len(batch))
    return failed, iterations


def report(
    summary: PredictSummary,
    outputs: dict[StereoPairFiles, dict[str, Path]],
    output: Path,
    submission: str | None = None,
    state: Any | None = None,
) -> int:
    """
    On the main process: writes a submission's zip (when every pair was written) and prints the run's summary and
    which pairs failed. Returns the exit code (0: all written, 1: some not), on every process.
    """
    if state is None or state.is_main_process:
        if submission is not None and not summary.failed:
            paths = [path for paths in outputs.values() for path in paths.values()]
            print(f"submission: {write_submission_zip(output, paths)}")
        print(f"{summary.line()} (outputs in {output})")
        if summary.failed:
            print(f"failed: {listing(summary.failed)}", file=sys.stderr)
    return 1 if summary.failed else 0


__all__ = [
    "SHIPPED_MODEL",
    "SHIPPED_MODEL_NAME",
    "PredictOptions",
    "load_pair",
    "load_pipeline",
    "prediction_files",
    "report",
    "run_pairs",
    "share_pairs",
    "shipped_model_path",
    "write_outputs",
]
