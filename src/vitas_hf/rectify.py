"""
Rectify stereo pairs with a calibration file: `vitas-hf rectify --calibration FILE --left L --right R --output DIR`.

`--left` and `--right` are two files, two folders (paired by file name) or two globs (paired in sorted order), as for
`vitas-hf predict`. The output folder gets `left/<name>.png` and `right/<name>.png` (rectified with OpenCV, the remap
tables computed once per image size) and `rectified_calibration.json` (focal length, principal point, baseline in
metres, doffs, Q), so that `vitas-hf predict --left DIR/left --right DIR/right --calibration
DIR/rectified_calibration.json` predicts them. Existing files are not replaced without `--overwrite`. Exit code: 0
when every pair was written, 1 when some failed, 2 when the arguments were refused before writing (one line
`vitas-hf rectify: error: ...`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

from .camera import BASELINE_UNITS, CalibrationError, StereoRectifier, read_calibration
from .cli import refused_input
from .data.io import read_image
from .errors import InputError, OutputFileError, UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `vitas-hf rectify` flags."""
    parser.add_argument("--calibration", type=Path, required=True, help="calibration file (see docs/camera.md)")
    parser.add_argument("--baseline-unit", choices=sorted(BASELINE_UNITS), help="unit of T in an OpenCV file")
    parser.add_argument("--left", required=True, help="left image, folder of left images, or glob pattern (quote it)")
    parser.add_argument("--right", required=True, help="right image, folder of right images, or glob pattern")
    parser.add_argument("--output", type=Path, required=True, help="folder to write left/, right/ and the JSON into")
    parser.add_argument(
        "--alpha",
        type=float,
        default=0.0,
        help="cv2.stereoRectify's alpha: 0 keeps only pixels both views see (default), 1 keeps every pixel",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")


def main(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf rectify`; returns 0 when every pair was written, 1 when some failed.

    Raises:
        UsageError: the arguments or the calibration were refused before anything was written (`vitas-hf` exits 2).
    """
    from .predict import _listing, check_outputs, pair_arguments

    if not 0 <= args.alpha <= 1:
        raise UsageError(f"--alpha must be between 0 and 1, got {args.alpha}")
    with refused_input():  # the user's calibration file
        calibration = read_calibration(args.calibration, args.baseline_unit)
    rectifier = StereoRectifier(calibration, alpha=args.alpha)
    pairs = pair_arguments(args.left, args.right)
    names = [pair.name for pair in pairs]
    if len(set(names)) < len(names):
        raise OutputFileError(f"Pairs would write to the same output names: {_listing(names)}")
    outputs = [(args.output / "left" / f"{name}.png", args.output / "right" / f"{name}.png") for name in names]
    calibration_path = args.output / "rectified_calibration.json"
    inputs = {path.resolve() for pair in pairs for path in (pair.left, pair.right)}
    check_outputs([calibration_path, *(path for paths in outputs for path in paths)], inputs, args.overwrite)

    failed, cameras = [], {}
    for pair, (left_path, right_path) in zip(pairs, outputs, strict=True):
        try:
            left, right = rectifier.rectify(read_image(pair.left), read_image(pair.right), str(pair.left))
        except (InputError, CalibrationError) as error:  # unreadable images, or not the calibration's size
            failed.append(pair.name)
            print(f"failed {pair.name}: {error}", file=sys.stderr)
            continue
        left_path.parent.mkdir(parents=True, exist_ok=True)
        right_path.parent.mkdir(parents=True, exist_ok=True)
        for path, view in ((left_path, left), (right_path, right)):
            cv2.imwrite(str(path), cv2.cvtColor(view, cv2.COLOR_RGB2BGR) if view.ndim == 3 else view)
        size = (left.shape[1], left.shape[0])
        cameras.setdefault(size, rectifier.rectified_calibration(size))
    if len(cameras) > 1:
        print(f"failed: the pairs have {len(cameras)} sizes; rectified_calibration.json needs one", file=sys.stderr)
        return 1
    if cameras:
        next(iter(cameras.values())).save(calibration_path)
    print(f"{len(pairs) - len(failed)} rectified, {len(failed)} failed (outputs in {args.output})")
    return 1 if failed or not cameras else 0
