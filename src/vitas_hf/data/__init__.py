"""Data: file formats for stereo images and disparity maps, and stereo sets as Hugging Face datasets."""

import importlib
from typing import Any

from .io import (
    DisparityFileError,
    ImageFileError,
    read_image,
    read_kitti_disparity,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)

LAZY = {name: ".hf_datasets" for name in ("STEREO_FEATURES", "StreamingStereoDataset", "to_hf_dataset")}
"""Imported on first use: they need `datasets` and torch, which would delay every command that reads a file."""


def __getattr__(name: str) -> Any:
    if name in LAZY:
        return getattr(importlib.import_module(LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "STEREO_FEATURES",
    "DisparityFileError",
    "ImageFileError",
    "StreamingStereoDataset",
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "write_kitti_disparity",
    "to_hf_dataset",
    "write_pfm",
]
