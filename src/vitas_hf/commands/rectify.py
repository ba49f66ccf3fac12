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
from pathlib import Path

from ..camera import StereoRectifier
from ..errors import UsageError
from ..outputs import check_writable
from ..pairs import pair_arguments
from ..rectify import plan_rectified_pairs, rectify_pairs
from .arguments import add_calibration_arguments, add_pair_arguments, read_calibration_arguments


def rectify_command_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds `vitas-hf rectify` and its flags to `subparsers`."""
    parser = subparsers.add_parser("rectify", help=__doc__.strip().splitlines()[0], description=__doc__)
    add_calibration_arguments(parser, required=True)
    add_pair_arguments(parser, required=True)
    parser.add_argument("--output", type=Path, required=True, help="folder to write left/, right/ and the JSON into")
    parser.add_argument(
        "--alpha",
        type=float,
        default=0.0,
        help="cv2.stereoRectify's alpha: 0 keeps only pixels both views see (default), 1 keeps every pixel",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    parser.set_defaults(run=rectify_command)
    return parser


def rectify_command(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf rectify`; returns 0 when every pair was written, 1 when some failed.

    Raises:
        UsageError, InputError: the arguments or the calibration were refused before anything was written
            (`vitas-hf` exits 2).
    """
    if not 0 <= args.alpha <= 1:
        raise UsageError(f"--alpha must be between 0 and 1, got {args.alpha}")
    rectifier = StereoRectifier(read_calibration_arguments(args), alpha=args.alpha)
    outputs = plan_rectified_pairs(pair_arguments(args.left, args.right), args.output, args.overwrite)
    check_writable(args.output)
    return rectify_pairs(rectifier, outputs, args.output)


__all__ = ["rectify_command", "rectify_command_parser"]
