"""
What the commands share: the parser whose refusals are [`~vitas_hf.errors.UsageError`]s, the flags several commands
take (defined once here), argument types, and the checks of what a user names (a model, a loaded input).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import re
from collections.abc import Callable, Iterator
from pathlib import Path

from ..camera import (
    BASELINE_UNITS,
    KITTI_CAMERA_PAIRS,
    RectifiedCalibration,
    StereoCalibration,
    read_calibration,
)
from ..errors import UsageError, one_line
from ..hardware import DTYPE_NAMES
from ..modeling_vitastereo import AUTO_ITERATIONS

HUB_ID = re.compile(r"[\w.-]+(/[\w.-]+)?")
"""A Hugging Face Hub repository id: `name` or `namespace/name`."""
AUTO_DTYPE = "auto"
DTYPE_ALIASES = {"fp32": "float32", "fp16": "float16", "bf16": "bfloat16"}
"""Older spellings of `--dtype` (`vitas-hf export`'s first names), still accepted."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, whose refusals (a missing or malformed flag) are [`UsageError`]s like the commands' own."""

    def error(self, message: str):
        raise UsageError(message, self.prog)


def log_progress() -> None:
    """Prints the library's INFO messages (what a long command is doing), one per line; other packages' only from
    WARNING up (ONNX's passes log thousands of INFO lines)."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("vitas_hf").setLevel(logging.INFO)


def positive(kind: type[int] | type[float], zero: bool = False) -> Callable[[str], int | float]:
    """An argument type: a finite number of `kind` above 0 (or from 0 with `zero`); argparse names a malformed one
    as `invalid int value`."""

    def parse(text: str) -> int | float:
        value = kind(text)  # a ValueError: argparse's "invalid <kind> value: ..."
        if not (math.isfinite(value) and (value >= 0 if zero else value > 0)):
            raise argparse.ArgumentTypeError(f"must be {'non-negative' if zero else 'positive'}, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


positive_int = positive(int)
positive_float = positive(float)
non_negative_int = positive(int, zero=True)
non_negative_float = positive(float, zero=True)


def add_dataset_reader_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The flags of the dataset readers' options ([`~vitas_hf.data.layouts.reader_options`]), as the training and
    evaluation scripts name them; [`dataset_reader_options`] reads them back."""
    from ..data.synthetic import SCENE_MIXES  # the data stack (datasets, OpenCV) only for the scripts that read data

    parser.add_argument("--sceneflow_pass", default="finalpass", choices=("finalpass", "cleanpass"))
    parser.add_argument("--middlebury_resolution", default="F", choices=("F", "H", "Q"))
    parser.add_argument(
        "--synthetic_size",
        nargs=2,
        type=positive_int,
        default=(320, 640),
        metavar=("HEIGHT", "WIDTH"),
        help="size of the rendered synthetic scenes (before augmentation and cropping)",
    )
    parser.add_argument(
        "--synthetic_num_samples", type=positive_int, help="synthetic scenes per split (default 200000 / 48)"
    )
    parser.add_argument(
        "--synthetic_max_disparity", type=positive_float, default=128.0, help="largest synthetic disparity"
    )
    parser.add_argument(
        "--synthetic_scene_mix",
        default="layers",
        choices=sorted(SCENE_MIXES),
        help="synthetic scenes: 'layers' (planar layers) or 'kinds' (also curved, thin, edge, untextured scenes)",
    )
    parser.add_argument(
        "--val_fraction",
        type=positive_float,
        help="'folder': the share of stems held out for evaluation (every 1/f-th), where there is no split.json",
    )
    parser.add_argument(
        "--disparity_scale",
        type=positive_float,
        default=256.0,
        help="'folder': 16-bit PNG disparities hold disparity x this",
    )


def dataset_reader_options(name: str, args: argparse.Namespace) -> dict:
    """The reader options of dataset `name` from the flags of [`add_dataset_reader_arguments`]."""
    from ..data.layouts import reader_options

    return reader_options(
        name,
        args.sceneflow_pass,
        args.middlebury_resolution,
        synthetic_size=tuple(args.synthetic_size),
        synthetic_num_samples=args.synthetic_num_samples,
        synthetic_max_disparity=args.synthetic_max_disparity,
        synthetic_scene_mix=args.synthetic_scene_mix,
        val_fraction=args.val_fraction,
        disparity_scale=args.disparity_scale,
    )


def dtype_name(text: str) -> str:
    """`--dtype`'s value: a name of [`~vitas_hf.hardware.DTYPE_NAMES`] (or `auto`), older spellings mapped to it."""
    return DTYPE_ALIASES.get(text, text)


def add_pair_arguments(parser: argparse.ArgumentParser, required: bool = False) -> None:
    """`--left` and `--right`: two image files, two folders (paired by file name) or two glob patterns."""
    parser.add_argument(
        "--left", required=required, help="left image, folder of left images, or glob pattern (quote it)"
    )
    parser.add_argument(
        "--right", required=required, help="right image, folder of right images, or glob pattern (quote it)"
    )


CALIBRATION_HELP = (
    "stereo calibration: OpenCV .yaml/.xml/.json (K1, D1, K2, D2, R, T; or stereo_calib's intrinsics.yml with "
    "--calibration-right extrinsics.yml), ROS camera_info (the left camera's, with --calibration-right), Kalibr "
    "camchain.yaml, KITTI calib (P2/P3, P_rect_02/03), Middlebury calib.txt or a rectified_calibration.json"
)


def add_calibration_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup, required: bool = False, help: str = CALIBRATION_HELP
) -> None:
    """`--calibration` and the flags that say how to read it: `--calibration-right`, `--kitti-cameras`,
    `--baseline-unit` (see [`~vitas_hf.camera.read_calibration`])."""
    parser.add_argument("--calibration", type=Path, required=required, help=help)
    parser.add_argument(
        "--calibration-right",
        type=Path,
        metavar="FILE",
        help="the second file of a two-file calibration: the right camera's ROS camera_info, or OpenCV stereo_calib's "
        "extrinsics.yml",
    )
    parser.add_argument(
        "--kitti-cameras",
        choices=sorted(KITTI_CAMERA_PAIRS),
        help="KITTI's camera pair: colour (P2/P3, P_rect_02/03; the default) or grey (P0/P1, P_rect_00/01)",
    )
    parser.add_argument(
        "--baseline-unit",
        choices=sorted(BASELINE_UNITS),
        help="unit of T in an OpenCV file (the other formats define theirs and refuse another)",
    )


def read_calibration_arguments(args: argparse.Namespace) -> StereoCalibration | RectifiedCalibration:
    """The calibration that [`add_calibration_arguments`]'s flags name, read; refuses the file in one line."""
    with refused_input():  # the user's calibration file
        return read_calibration(
            args.calibration, args.baseline_unit, second_path=args.calibration_right, kitti_cameras=args.kitti_cameras
        )


def iteration_count(text: str) -> int | str:
    """An argument type: a positive number of refinement iterations, or `auto` (stop when the update converged)."""
    if text == AUTO_ITERATIONS:
        return AUTO_ITERATIONS
    try:
        return positive_int(text)
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"must be a positive whole number or {AUTO_ITERATIONS}, got {text}") from None


def add_num_iterations_argument(parser: argparse.ArgumentParser, fixed_count: bool = False) -> None:
    """`--num-iterations N|auto`: the back end's refinement iterations; with `fixed_count` (an exported graph, whose
    loop is unrolled) the help says that `auto` is refused, which the command does in its own words."""
    if fixed_count:
        help = (
            "refinement iterations unrolled into the graph (default: the model's eval_iterations); auto is refused: "
            "an exported graph runs a fixed count"
        )
    else:
        help = (
            "refinement iterations of the back end (default: the model's eval_iterations); auto: each pair stops "
            "when its update has converged (--tolerance), at most eval_iterations"
        )
    parser.add_argument("--num-iterations", type=iteration_count, metavar="N|auto", help=help)


def add_dtype_argument(parser: argparse.ArgumentParser, default: str, help: str, auto: bool = False) -> None:
    """`--dtype`: one of [`~vitas_hf.hardware.DTYPE_NAMES`] (and `auto` where `auto`), fp32 / fp16 / bf16 too."""
    names = ([AUTO_DTYPE] if auto else []) + list(DTYPE_NAMES)
    parser.add_argument("--dtype", type=dtype_name, choices=names, default=default, help=help)


def check_model_source(model: str, flag: str) -> None:
    """Refuses a model (given by `flag`) that is neither a local model folder (with its config.json) nor shaped like a
    Hub id, saying which."""
    path = Path(model)
    if path.is_file():
        raise UsageError(
            f"{flag} {model} is a file; give the folder saved with save_pretrained (config.json, weights)"
        )
    if path.is_dir() and not (path / "config.json").is_file():
        raise UsageError(
            f"{flag} {model} is not a model folder (no config.json); give a folder saved with save_pretrained, such "
            "as a training run's best/ or final/ (its checkpoint-N folders hold the training state)"
        )
    if path.exists():
        return
    if not HUB_ID.fullmatch(model):
        raise UsageError(f"{flag} {model}: no such local folder (and not a Hub id, 'name' or 'namespace/name')")
    if path.parent != Path(".") and path.parent.is_dir():  # 'models/name' next to a local models/: a mistyped path
        present = sorted(child.name for child in path.parent.iterdir() if (child / "config.json").is_file())
        raise UsageError(
            f"{flag} {model}: no such local folder (model folders in {path.parent}/: {', '.join(present) or 'none'})"
        )


@contextlib.contextmanager
def refused_input(prefix: str = "") -> Iterator[None]:
    """
    Turns the OSError or ValueError of loading a user's input into a one-line [`UsageError`], after `prefix` (a
    [`UsageError`] passes as it is, keeping its command). Wrap the one call that loads the input, not a block: a
    bug's ValueError elsewhere must keep its traceback.
    """
    try:
        yield
    except UsageError:  # said already, with its command
        raise
    except (OSError, ValueError) as error:
        raise UsageError(prefix + one_line(error)) from None


__all__ = [
    "AUTO_DTYPE",
    "CALIBRATION_HELP",
    "DTYPE_ALIASES",
    "HUB_ID",
    "ArgumentParser",
    "add_calibration_arguments",
    "add_dataset_reader_arguments",
    "add_dtype_argument",
    "add_num_iterations_argument",
    "add_pair_arguments",
    "check_model_source",
    "dataset_reader_options",
    "dtype_name",
    "iteration_count",
    "non_negative_float",
    "non_negative_int",
    "positive",
    "positive_float",
    "positive_int",
    "read_calibration_arguments",
    "refused_input",
]
