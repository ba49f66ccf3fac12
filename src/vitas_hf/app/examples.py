"""The app's one-click example: the Middlebury Motorcycle pair with its `calib.txt`, shipped in the wheel."""

from __future__ import annotations

from pathlib import Path

EXAMPLE_FILES = ("im0.png", "im1.png", "calib.txt")
"""The example's left view, right view and calibration, in that order."""


def example_folder() -> Path | None:
    """
    The Motorcycle pair's folder: `vitas_hf/examples/motorcycle` in an installed wheel (package data), else
    `examples/data/motorcycle` of the source checkout this package runs from; None where neither holds its files.
    """
    package = Path(__file__).resolve().parents[1]
    for folder in (package / "examples" / "motorcycle", package.parents[1] / "examples" / "data" / "motorcycle"):
        if all((folder / name).is_file() for name in EXAMPLE_FILES):
            return folder
    return None


__all__ = ["EXAMPLE_FILES", "example_folder"]
