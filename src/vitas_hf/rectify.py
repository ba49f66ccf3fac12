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
from pathlib import Path

import cv2

from .camera import CalibrationError, StereoRectifier
from .data.io import read_image
from .errors import InputError
from .pairs import StereoPairFiles, plan_pair_outputs

CALIBRATION_NAME = "rectified_calibration.json"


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
        return {view: output / view / f"{name}.png" for view in ("left", "right")}

    return plan_pair_outputs(pairs, files, overwrite, extra=[output / CALIBRATION_NAME])


def rectify_pairs(rectifier: StereoRectifier, outputs: dict[StereoPairFiles, dict[str, Path]], output: Path) -> int:
    """
    Rectifies and writes every pair of [`plan_rectified_pairs`], then the rectified calibration; prints what it did
    and returns 0 when every pair was written, 1 when some failed (an unreadable image, or one not of the
    calibration's size) or the pairs have several sizes (the calibration needs one).
    """
    failed, cameras = [], {}
    for pair, paths in outputs.items():
        try:
            left, right = rectifier.rectify(read_image(pair.left), read_image(pair.right), str(pair.left))
        except (InputError, CalibrationError) as error:  # unreadable images, or not the calibration's size
            failed.append(pair.name)
            print(f"failed {pair.name}: {error}", file=sys.stderr)
            continue
        for path, view in ((paths["left"], left), (paths["right"], right)):
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(view, cv2.COLOR_RGB2BGR) if view.ndim == 3 else view)
        size = (left.shape[1], left.shape[0])
        cameras.setdefault(size, rectifier.rectified_calibration(size))
    if len(cameras) > 1:
        print(f"failed: the pairs have {len(cameras)} sizes; {CALIBRATION_NAME} needs one", file=sys.stderr)
        return 1
    if cameras:
        next(iter(cameras.values())).save(output / CALIBRATION_NAME)
    print(f"{len(outputs) - len(failed)} rectified, {len(failed)} failed (outputs in {output})")
    return 1 if failed or not cameras else 0


__all__ = ["CALIBRATION_NAME", "plan_rectified_pairs", "rectify_pairs"]
