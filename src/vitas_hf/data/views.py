"""
The folder and file names of the public stereo layouts, in a module of names only (no `datasets` import), for the
dataset readers, `vitas-hf predict --input` and the benchmark submissions alike.
"""

from __future__ import annotations

KITTI_FOLDERS = {
    2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
    2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
}
"""KITTI's folders under `training/` (the views also under `testing/`), by year: left view, right view, disparity,
non-occluded disparity."""
SCENE_VIEWS = ("im0.png", "im1.png")
"""Middlebury and ETH3D: the left and the right view in each scene's folder."""

__all__ = ["KITTI_FOLDERS", "SCENE_VIEWS"]
