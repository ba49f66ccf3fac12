"""
The files a run writes, planned before anything runs and written one at a time: for image pairs and folders, video
frames, rectified pairs and benchmark submissions alike.

A plan names every output file by kind (`"color"`, `"kitti"`, `"pfm"`, ...) and is refused where a file would
replace an input, or (without `--overwrite`) an existing file. Every file is written through
[`~vitas_hf.data.io.write_atomically`], so a killed run leaves none half-written under its final name.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .data.io import remove_partial_files, write_atomically, write_kitti_disparity, write_pfm
from .errors import OutputFileError

MAX_LISTED = 10
"""A message lists this many items at most, then says how many more."""


def listing(items: Sequence[Any]) -> str:
    """The first [`MAX_LISTED`] items joined by `, `, and how many more (`a, b and 3 more`), for one-line messages."""
    shown = ", ".join(str(item) for item in items[:MAX_LISTED])
    return shown + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


def output_paths(name: str, output: Path, save_npy: bool, with_depth: bool) -> dict[str, Path]:
    """The prediction files of pair (or frame) `name` in folder `output`, by kind."""
    paths = {
        "color": output / f"{name}_color.png",
        "kitti": output / f"{name}_disp.png",
        "pfm": output / f"{name}_disp.pfm",
    }
    if save_npy:
        paths["npy"] = output / f"{name}_disp.npy"
    if with_depth:
        paths["depth_pfm"] = output / f"{name}_depth.pfm"
        if save_npy:
            paths["depth_npy"] = output / f"{name}_depth.npy"
    return paths


def check_outputs(paths: Iterable[Path], inputs: set[Path], overwrite: bool) -> None:
    """
    Refuses outputs that would replace an input (`inputs`: resolved paths), or existing files without `overwrite`.

    Raises:
        OutputFileError: naming the files.
    """
    paths = list(paths)
    clobbered = [path for path in paths if path.resolve() in inputs]
    if clobbered:
        raise OutputFileError(f"outputs would replace input images: {listing(clobbered)}")
    existing = [path for path in paths if path.exists()]
    if existing and not overwrite:
        raise OutputFileError(f"refusing to overwrite {listing(existing)} (pass --overwrite)")


def plan_outputs(
    names: Sequence[str],
    files: Callable[[str, int], dict[str, Path]],
    inputs: Iterable[Path],
    overwrite: bool,
    extra: Sequence[Path] = (),
) -> list[dict[str, Path]]:
    """
    The output files of each of `names` by kind, `files(name, index)`, checked with [`check_outputs`] together with
    the run's `extra` files (a movie, a calibration) against the input files `inputs`.
    """
    planned = [files(name, index) for index, name in enumerate(names)]
    paths = [*extra, *(path for paths in planned for path in paths.values())]
    check_outputs(paths, {Path(path).resolve() for path in inputs}, overwrite)
    return planned


def completed(outputs: Mapping[Any, dict[str, Path]]) -> list[Any]:
    """The keys of `outputs` whose files are all there (what `--skip-existing` keeps)."""
    return [key for key, paths in outputs.items() if all(path.exists() for path in paths.values())]


def remove_partial_outputs(outputs: Mapping[Any, dict[str, Path]]) -> None:
    """Removes the temporary files a killed run left beside any of the planned `outputs`."""
    for paths in outputs.values():
        for path in paths.values():
            remove_partial_files(path)


def write_prediction(result: dict, paths: dict[str, Path]) -> None:
    """Writes one pipeline result to the files [`output_paths`] named, each one atomically."""
    disparity = result["predicted_disparity"].numpy()
    write_atomically(paths["color"], result["disparity"].save)
    write_atomically(paths["kitti"], lambda path: write_kitti_disparity(path, disparity))
    write_atomically(paths["pfm"], lambda path: write_pfm(path, disparity))
    if "npy" in paths:
        write_atomically(paths["npy"], lambda path: np.save(path, disparity))
    if "depth_pfm" in paths:
        depth = result["depth"].numpy()
        write_atomically(paths["depth_pfm"], lambda path: write_pfm(path, depth))
        if "depth_npy" in paths:
            write_atomically(paths["depth_npy"], lambda path: np.save(path, depth))


__all__ = [
    "MAX_LISTED",
    "check_outputs",
    "completed",
    "listing",
    "output_paths",
    "plan_outputs",
    "remove_partial_outputs",
    "write_prediction",
]
