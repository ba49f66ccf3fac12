"""
The files a run writes, planned before anything runs and written one at a time: for image pairs and folders, video
frames, rectified pairs and benchmark submissions alike.

A plan names every output file by kind (`"color"`, `"kitti"`, `"pfm"`, ...) and is refused where a file would
replace an input, or (without `--overwrite`) an existing file. Every file is written through
[`~vitas_hf.data.io.write_atomically`], so a killed run leaves none half-written under its final name.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .confidence import confidence_to_uint8
from .data.io import remove_partial_files, write_atomically, write_image, write_kitti_disparity, write_pfm
from .errors import OutputFileError

MAX_LISTED = 10
"""A message lists this many items at most, then says how many more."""


def listing(items: Sequence[Any]) -> str:
    """The first [`MAX_LISTED`] items joined by `, `, and how many more (`a, b and 3 more`), for one-line messages."""
    shown = ", ".join(str(item) for item in items[:MAX_LISTED])
    return shown + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


def output_paths(
    name: str, output: Path, save_npy: bool, with_depth: bool, with_confidence: bool = False
) -> dict[str, Path]:
    """The prediction files of pair (or frame) `name` in folder `output`, by kind."""
    paths = {
        "color": output / f"{name}_color.png",
        "kitti": output / f"{name}_disp.png",
        "pfm": output / f"{name}_disp.pfm",
    }
    if save_npy:
        paths["npy"] = output / f"{name}_disp.npy"
    if with_confidence:
        paths["confidence"] = output / f"{name}_confidence.png"
        if save_npy:
            paths["confidence_npy"] = output / f"{name}_confidence.npy"
    if with_depth:
        paths["depth_pfm"] = output / f"{name}_depth.pfm"
        if save_npy:
            paths["depth_npy"] = output / f"{name}_depth.npy"
    return paths


OVERWRITE_REMEDY = "pass --overwrite"
"""What the refusal of existing outputs tells a user to do; `vitas-hf predict` adds its `--skip-existing`."""
RESUME_REMEDY = "pass --overwrite, or --skip-existing to resume"


def check_outputs(paths: Iterable[Path], inputs: set[Path], overwrite: bool, remedy: str = OVERWRITE_REMEDY) -> None:
    """
    Refuses outputs that would replace an input (`inputs`: resolved paths), or existing files without `overwrite`
    (saying `remedy`).

    Raises:
        OutputFileError: naming the files.
    """
    paths = list(paths)
    clobbered = [path for path in paths if path.resolve() in inputs]
    if clobbered:
        raise OutputFileError(f"outputs would replace input images: {listing(clobbered)}")
    existing = [path for path in paths if path.exists()]
    if existing and not overwrite:
        raise OutputFileError(f"refusing to overwrite {listing(existing)} ({remedy})")


def plan_outputs(
    names: Sequence[str],
    files: Callable[[str, int], dict[str, Path]],
    inputs: Iterable[Path],
    overwrite: bool,
    extra: Sequence[Path] = (),
    remedy: str = OVERWRITE_REMEDY,
) -> list[dict[str, Path]]:
    """
    The output files of each of `names` by kind, `files(name, index)`, checked with [`check_outputs`] together with
    the run's `extra` files (a movie, a calibration) against the input files `inputs`.
    """
    planned = [files(name, index) for index, name in enumerate(names)]
    paths = [*extra, *(path for paths in planned for path in paths.values())]
    check_outputs(paths, {Path(path).resolve() for path in inputs}, overwrite, remedy)
    return planned


def completed(outputs: Mapping[Any, dict[str, Path]]) -> list[Any]:
    """The keys of `outputs` whose files are all there (what `--skip-existing` keeps)."""
    return [key for key, paths in outputs.items() if all(path.exists() for path in paths.values())]


def remove_partial_outputs(outputs: Mapping[Any, dict[str, Path]]) -> None:
    """Removes the temporary files a killed run left beside any of the planned `outputs`."""
    for paths in outputs.values():
        for path in paths.values():
            remove_partial_files(path)


Writer = Callable[[Path], object]
"""Writes one file at the path it is given (a temporary name beside the final one)."""


def write_files(writers: Mapping[Path, Writer]) -> None:
    """
    Writes each file of `writers` through [`~vitas_hf.data.io.write_atomically`]. When one cannot be written, those
    written before it are removed, so that one result's files are there whole or not at all.

    Raises:
        OSError: `cannot write <path>: <reason>` (a full disk, a read-only folder, an encoder that failed).
    """
    written = []
    try:
        for path, write in writers.items():
            try:
                write_atomically(path, write)
            except OSError as error:
                raise OSError(f"cannot write {path}: {error.strerror or error}") from error
            written.append(path)
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        raise


def prediction_writers(result: dict, paths: dict[str, Path]) -> dict[Path, Writer]:
    """The writers of one pipeline result's files that [`output_paths`] named, for [`write_files`]."""
    disparity = result["predicted_disparity"].numpy()
    writers = {
        paths["color"]: result["disparity"].save,
        paths["kitti"]: lambda path: write_kitti_disparity(path, disparity),
        paths["pfm"]: lambda path: write_pfm(path, disparity),
    }
    if "npy" in paths:
        writers[paths["npy"]] = lambda path: np.save(path, disparity)
    if "confidence" in paths:
        confidence = result["confidence"]
        writers[paths["confidence"]] = lambda path: write_image(path, confidence_to_uint8(confidence))
        if "confidence_npy" in paths:
            writers[paths["confidence_npy"]] = lambda path: np.save(path, confidence.numpy())
    if "depth_pfm" in paths:
        depth = result["depth"].numpy()
        writers[paths["depth_pfm"]] = lambda path: write_pfm(path, depth)
        if "depth_npy" in paths:
            writers[paths["depth_npy"]] = lambda path: np.save(path, depth)
    return writers


def write_prediction(result: dict, paths: dict[str, Path]) -> None:
    """Writes one pipeline result to the files [`output_paths`] named, whole or not at all ([`write_files`])."""
    write_files(prediction_writers(result, paths))


def check_writable(folder: Path) -> None:
    """
    Refuses an output folder that is a file, lies below a file, or cannot be written: a probe file is created and
    removed in the nearest folder that exists (nothing else is written).

    Raises:
        OutputFileError: naming the folder and why.
    """
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        where = "" if existing == folder else f" ({existing} is a file)"
        raise OutputFileError(f"cannot write into {folder}: not a folder{where}")
    try:
        descriptor, probe = tempfile.mkstemp(prefix=".vitas-hf-probe-", dir=existing)
    except OSError as error:
        raise OutputFileError(f"cannot write into {existing}: {error.strerror or error}") from None
    os.close(descriptor)
    os.unlink(probe)


__all__ = [
    "OVERWRITE_REMEDY",
    "RESUME_REMEDY",
    "MAX_LISTED",
    "Writer",
    "check_outputs",
    "check_writable",
    "completed",
    "listing",
    "output_paths",
    "plan_outputs",
    "prediction_writers",
    "remove_partial_outputs",
    "write_files",
    "write_prediction",
]
