"""
Rectify stereo pairs with a calibration and write them: the library side of `vitas-hf rectify`
([`~vitas_hf.commands.rectify`]).

Each pair `<name>` gets `left/<name>.png` and `right/<name>.png` (rectified with OpenCV, the remap tables computed once
per image size), and the run `rectified_calibration.json` (focal length, principal point, baseline in metres, doffs,
Q), so that `vitas-hf predict --left DIR/left --right DIR/right --calibration DIR/rectified_calibration.json`
predicts them.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

from .camera import StereoRectifier
from .data.io import read_image, write_image
from .errors import InputError
from .outputs import remove_partial_outputs, write_files
from .pairs import StereoPairFiles, plan_pair_outputs

CALIBRATION_NAME = "rectified_calibration.json"
VIEWS = ("left", "right")
"""The output's folders of the rectified views."""


def plan_rectified_pairs(
    pairs: list[StereoPairFiles], output: Path, overwrite: bool = False
) -> dict[StereoPairFiles, dict[str, Path]]:
    """
    Each pair's rectified views, `{"left": <output>/left/<name>.png, "right": <output>/right/<name>.png}`.

    Raises:
        OutputFileError: two pairs share a name, or a file would replace an input or (without `overwrite`) an
            existing file, `<output>/rectified_calibration.json` included.
    """

    def files(name: str, index: int) -> dict[str, Path]:
        return {view: output / view / f"{name}.png" for view in VIEWS}

    return plan_pair_outputs(pairs, files, overwrite, extra=[output / CALIBRATION_NAME])


def rectify_pairs(rectifier: StereoRectifier, outputs: dict[StereoPairFiles, dict[str, Path]], output: Path) -> int:
    """
    Rectifies and writes every pair of [`plan_rectified_pairs`], then the rectified calibration; prints what it did
    and returns 0 when every pair was written, 1 when some failed (an unreadable image, or one not of the
    calibration's size) or the pairs have several sizes (the calibration needs one).
    """
    remove_partial_outputs(outputs)
    failed, cameras = [], {}
    try:
        for pair, paths in outputs.items():
            try:
                left, right = rectifier.rectify(
                    read_image(pair.left, keep_depth=True), read_image(pair.right, keep_depth=True), str(pair.left)
                )
            except InputError as error:  # unreadable images, or not the calibration's size
                failed.append(pair.name)
                print(f"failed {pair.name}: {error}", file=sys.stderr)
                continue
            views = dict(zip(VIEWS, (left, right), strict=True))
            write_files({paths[view]: partial(write_image, image=image) for view, image in views.items()})
            size = (left.shape[1], left.shape[0])
            cameras.setdefault(size, rectifier.rectified_calibration(size))
        if len(cameras) > 1:
            print(f"failed: the pairs have {len(cameras)} sizes; {CALIBRATION_NAME} needs one", file=sys.stderr)
            return 1
        if cameras:
            write_files({output / CALIBRATION_NAME: next(iter(cameras.values())).save})
    except OSError as error:  # a full disk, a folder made read-only: the pairs left would fail alike
        print(f"failed: {error}; stopped, the pairs written before are complete", file=sys.stderr)
        return 1
    print(f"{len(outputs) - len(failed)} rectified, {len(failed)} failed (outputs in {output})")
    return 1 if failed or not cameras else 0


__all__ = ["CALIBRATION_NAME", "VIEWS", "plan_rectified_pairs", "rectify_pairs"]
