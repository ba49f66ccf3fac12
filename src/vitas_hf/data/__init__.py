"""Data: file formats for stereo images and disparity maps."""

from .io import (
    DisparityFileError,
    ImageFileError,
    read_image,
    read_kitti_disparity,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)

__all__ = [
    "DisparityFileError",
    "ImageFileError",
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "write_kitti_disparity",
    "write_pfm",
]
