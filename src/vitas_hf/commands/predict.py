"""Predict disparity (and depth) for stereo pairs with a ViTAStereo model and write it to files.

Pairs come from `--left L --right R` (two files; two folders, paired by file name; or two globs, paired in sorted
order) or from `--input DIR`, a dataset folder in a known layout: KITTI 2015 (`image_2/`, `image_3/`), KITTI 2012
(`colored_0/`, `colored_1/`), Middlebury or ETH3D (`<scene>/im0.png`, `<scene>/im1.png`, named by scene).

Per pair `<name>`, the output folder gets `<name>_color.png` (colourised disparity), `<name>_disp.png` (KITTI 16-bit
PNG, disparity x 256, 0 where not positive), `<name>_disp.pfm` (float32), with `--save-npy` also `<name>_disp.npy`,
and with `--focal-length` and `--baseline` (or `--calibration`) also `<name>_depth.pfm` (metres; and `.npy`). What the
camera flags (`--calibration`, `--lr-check`, `--save-ply`) do is in `predict_camera`, video input in `video`. Existing
files are never replaced without `--overwrite` (`--skip-existing` keeps the pairs whose files are all there and
redoes the others; a video resumes at its first frame missing), and input files never; every file is written under a temporary name and renamed, so a killed run
leaves none half-written. `--submission kitti2015|kitti2012|middlebury|eth3d` writes a benchmark's test set in its
server's layout instead, and a zip of it ([`~vitas_hf.submission`]). Under `accelerate launch -m vitas_hf predict
...` the pairs are shared between the processes ([`~vitas_hf.processes`]). An unreadable pair is reported and
skipped. Exit code: 0 when every pair was written, 1 when some failed, 2 when the arguments were refused before
running (one line `vitas-hf predict: error: ...`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ..camera import StereoRectifier
from ..confidence import check_min_confidence
from ..consistency import DEFAULT_LR_THRESHOLD
from ..disparity import check_depth_camera
from ..errors import UsageError
from ..modeling_vitastereo import AUTO_ITERATIONS, DEFAULT_TOLERANCE
from ..outputs import RESUME_REMEDY, check_writable
from ..pairs import StereoPairFiles, pair_arguments, pair_dataset, plan_pair_outputs
from ..predict import PredictOptions, load_pipeline, prediction_files, report, run_pairs, share_pairs
from ..predict_camera import PredictCamera
from ..processes import PredictSummary, gather_summary, launched_state
from ..shipped_model import SHIPPED_MODEL, SHIPPED_MODEL_NAME
from ..submission import BENCHMARKS, check_method_name, find_test_pairs, submission_files
from ..video import plan_video, run_video
from ..visualization import COLORMAPS, DEFAULT_COLORMAP
from ..warm_start import DEFAULT_SCENE_CUT
from .arguments import (
    CALIBRATION_HELP,
    add_calibration_arguments,
    add_dtype_argument,
    add_num_iterations_argument,
    add_pair_arguments,
    check_model_source,
    positive_float,
    positive_int,
    read_calibration_arguments,
    refused_input,
)

VIDEO_FLAGS = ("left_video", "right_video", "side_by_side")


def predict_command_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds `vitas-hf predict` and its flags to `subparsers`."""
    parser = subparsers.add_parser("predict", help=__doc__.splitlines()[0], description=__doc__)
    parser.add_argument(
        "--model",
        default=str(SHIPPED_MODEL),
        help="folder of a saved ViTAStereoModel (config.json, weights); default: the model shipped with vitas-hf "
        f"({SHIPPED_MODEL_NAME}, trained on synthetic scenes, see its model card)",
    )
    add_pair_arguments(parser)
    parser.add_argument("--input", type=Path, help="dataset folder: KITTI 2015/2012, Middlebury or ETH3D layout")
    parser.add_argument("--output", type=Path, required=True, help="folder to write the predictions into")
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true", help="replace existing output files")
    existing.add_argument(
        "--skip-existing",
        action="store_true",
        help="resume: keep the pairs whose output files are all there, redo the others (video: resume at the first "
        "frame missing)",
    )
    parser.add_argument(
        "--submission",
        choices=tuple(BENCHMARKS),
        help="write the benchmark's test set (--input: its test folder) in its server's layout, and <output>.zip",
    )
    parser.add_argument(
        "--method-name", default="ViTAStereo", help="--submission middlebury: the METHOD in file names"
    )
    parser.add_argument("--allow-partial", action="store_true", help="--submission: run with test frames missing")
    parser.add_argument("--save-npy", action="store_true", help="also write float32 .npy files")
    add_num_iterations_argument(parser)
    parser.add_argument(
        "--tolerance",
        type=positive_float,
        metavar="PX",
        help=f"with --num-iterations auto: a pair stops when 90%% of its pixels moved less than PX full-resolution "
        f"pixels in one update (default {DEFAULT_TOLERANCE:g})",
    )
    resize = parser.add_mutually_exclusive_group()
    resize.add_argument("--max-size", type=positive_int, help="shrink pairs whose longer side is larger than this")
    resize.add_argument("--resize-scale", type=positive_float, help="resize pairs by this factor before the model")
    resize.add_argument(
        "--coarse-to-fine",
        type=positive_float,
        metavar="SCALE",
        help="predict each pair at SCALE (in (0, 1), e.g. 0.5) first, then start the full-size refinement from that "
        "answer; best with --num-iterations auto (docs/inference.md)",
    )
    parser.add_argument("--device", help="torch device, e.g. cpu or cuda:0 (default: the first GPU, else CPU)")
    add_dtype_argument(
        parser,
        default="auto",
        auto=True,
        help="compute dtype; auto: bfloat16 where the device computes it natively (CUDA, CPUs with AMX or AVX-512 "
        "BF16), float32 elsewhere",
    )
    parser.add_argument("--batch-size", type=positive_int, default=1, help="pairs per forward pass")
    parser.add_argument(
        "--memory-limit",
        type=positive_float,
        help="GiB a forward pass may need (estimated before it runs; larger pairs are refused with the estimate and "
        "a --max-size that fits); default: the memory available at that time",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="compile the model's repeated blocks (DINOv2 layers, the update step) with torch.compile: a slow first "
        "pass per size, faster ones after",
    )
    parser.add_argument("--focal-length", type=float, help="focal length in pixels; with --baseline writes depth")
    parser.add_argument("--baseline", type=float, help="camera baseline in metres; with --focal-length writes depth")
    parser.add_argument("--colormap", choices=sorted(COLORMAPS), default=DEFAULT_COLORMAP, help="colour scale")
    parser.add_argument("--max-disparity", type=float, help="top of the colour scale (default: 99th percentile)")
    add_camera_arguments(parser)
    add_video_arguments(parser)
    parser.set_defaults(run=predict_command)
    return parser


def add_camera_arguments(parser: argparse.ArgumentParser) -> None:
    """The camera flags of `vitas-hf predict` (see [`~vitas_hf.predict_camera.PredictCamera`])."""
    camera = parser.add_argument_group("camera (see docs/camera.md)")
    add_calibration_arguments(
        camera,
        help=CALIBRATION_HELP + "; unrectified pairs are rectified on the fly, depth uses its focal length, baseline "
        "and doffs (outputs are in the rectified left camera's frame)",
    )
    camera.add_argument(
        "--lr-check",
        type=positive_float,
        nargs="?",
        const=DEFAULT_LR_THRESHOLD,
        metavar="PX",
        help=f"left-right check (default {DEFAULT_LR_THRESHOLD:g} px when given): writes <name>_valid.png; depth and "
        "points keep only the pixels it passes (about twice the time: both views' disparity in one batch)",
    )
    camera.add_argument(
        "--save-confidence",
        action="store_true",
        help="write <name>_confidence.png, the model's confidence as 8-bit grey (255 x confidence in [0, 1]; with "
        "--save-npy also <name>_confidence.npy)",
    )
    camera.add_argument(
        "--min-confidence",
        type=float,
        metavar="C",
        help="blank the pixels whose confidence is below C (in [0, 1]) in depth, points and the coloured disparity, "
        "as --lr-check's mask does (both when both are given); one pass, no second view",
    )
    camera.add_argument("--save-ply", action="store_true", help="write <name>.ply point clouds (needs --calibration)")
    camera.add_argument("--max-depth", type=float, metavar="M", help="leave points farther than M metres out of PLYs")
    camera.add_argument(
        "--no-pair-check",
        action="store_true",
        help="skip the ORB check that warns about swapped or unrectified views",
    )


def add_video_arguments(parser: argparse.ArgumentParser) -> None:
    """The video flags of `vitas-hf predict` (see [`~vitas_hf.video`])."""
    video = parser.add_argument_group("video")
    video.add_argument("--left-video", type=Path, help="left camera's video (with --right-video)")
    video.add_argument("--right-video", type=Path, help="right camera's video (with --left-video)")
    video.add_argument("--side-by-side", type=Path, help="one video, left view in the left half of each frame")
    video.add_argument(
        "--warm-start",
        action="store_true",
        help="start each frame's refinement from the previous frame's disparity (frames one at a time; a frame whose "
        "first update says the scene changed is predicted again cold); for a static camera, with --num-iterations auto",
    )
    video.add_argument(
        "--scene-cut",
        type=positive_float,
        metavar="PX",
        help=f"with --warm-start: a first update larger than PX pixels is taken for a change of scene, a cut or "
        f"motion (default {DEFAULT_SCENE_CUT:g})",
    )


def check_device(device: str | None) -> None:
    """Refuses a `--device` that is no torch device or that this machine does not have."""
    if device is None:
        return
    try:
        requested = torch.device(device)
    except RuntimeError:
        raise UsageError(f"--device {device!r} is not a torch device (e.g. cpu, cuda, cuda:1, mps)") from None
    if requested.type == "cpu":
        return
    accelerator = torch.accelerator.current_accelerator()
    if accelerator is None or accelerator.type != requested.type:
        available = "only the CPU" if accelerator is None else f"cpu and {accelerator.type}"
        raise UsageError(f"--device {device}: this machine has no {requested.type} device ({available})")
    count = torch.accelerator.device_count()
    if requested.index is not None and requested.index >= count:
        raise UsageError(f"--device {device}: this machine has {count} {requested.type} device(s)")


def camera_from_arguments(args: argparse.Namespace) -> PredictCamera:
    """The run's [`PredictCamera`] from the camera flags, its calibration read; refuses flags that do not fit."""
    if args.calibration is not None and args.focal_length is not None:
        raise UsageError("Give --calibration or --focal-length and --baseline, not both")
    if args.save_ply and args.calibration is None:
        raise UsageError("--save-ply needs --calibration (the principal point, focal length and baseline)")
    if args.max_depth is not None and not (args.save_ply and args.max_depth > 0):
        raise UsageError(f"--max-depth must be positive and goes with --save-ply, got {args.max_depth}")
    if args.min_confidence is not None:
        with refused_input():
            check_min_confidence(args.min_confidence, "--min-confidence")
    rectifier = None
    if args.calibration is not None:
        rectifier = StereoRectifier(read_calibration_arguments(args))
    return PredictCamera(
        rectifier,
        args.lr_check,
        args.save_ply,
        args.max_depth,
        not args.no_pair_check,
        min_confidence=args.min_confidence,
        save_confidence=args.save_confidence,
    )


def predict_options(args: argparse.Namespace) -> PredictOptions:
    """The options of every pass, from the flags."""
    if args.tolerance is not None and args.num_iterations != AUTO_ITERATIONS:
        raise UsageError("--tolerance goes with --num-iterations auto")
    if args.warm_start and not any(getattr(args, flag) is not None for flag in VIDEO_FLAGS):
        raise UsageError("--warm-start is for video input (--left-video/--right-video or --side-by-side)")
    if args.scene_cut is not None and not args.warm_start:
        raise UsageError("--scene-cut goes with --warm-start")
    if args.warm_start and args.lr_check is not None:
        raise UsageError("--warm-start does not go with --lr-check (it has no right-view disparity to start from)")
    if args.coarse_to_fine is not None:
        if not args.coarse_to_fine < 1:
            raise UsageError(f"--coarse-to-fine must be a scale below 1 (e.g. 0.5), got {args.coarse_to_fine:g}")
        for flag, given in (("--warm-start", args.warm_start), ("--lr-check", args.lr_check is not None)):
            if given:
                raise UsageError(f"--coarse-to-fine does not go with {flag} (each sets where the refinement starts)")
    return PredictOptions(
        num_iterations=args.num_iterations,
        tolerance=args.tolerance,
        warm_start=args.warm_start,
        scene_cut=DEFAULT_SCENE_CUT if args.scene_cut is None else args.scene_cut,
        max_size=args.max_size,
        resize_scale=args.resize_scale,
        coarse_to_fine=args.coarse_to_fine,
        focal_length=args.focal_length,
        baseline=args.baseline,
        max_disparity=args.max_disparity,
        memory_limit=args.memory_limit,
        dtype=args.dtype,
        colormap=args.colormap,
        batch_size=args.batch_size,
    )


def find_pairs(args: argparse.Namespace) -> list[StereoPairFiles]:
    """The pairs `--left`/`--right`, `--input` or `--submission` name."""
    if args.submission is not None:
        if args.input is None or args.left is not None or args.right is not None:
            raise UsageError("--submission needs --input (the benchmark's test folder), not --left / --right")
        check_method_name(args.method_name)
        return find_test_pairs(args.submission, args.input, args.allow_partial)
    if args.input is not None:
        if args.left is not None or args.right is not None:
            raise UsageError("Give --input, or --left and --right, not both")
        return pair_dataset(args.input)
    if args.left is not None and args.right is not None:
        return pair_arguments(args.left, args.right)
    raise UsageError("Give --left and --right, or --input")


def video_sources(args: argparse.Namespace) -> tuple[Path, Path | None]:
    """The videos the video flags name: `(left, right)`, or `(side_by_side, None)`."""
    if args.side_by_side is not None:
        if args.left_video is not None or args.right_video is not None:
            raise UsageError("Give --side-by-side, or --left-video and --right-video, not both")
        sources = (args.side_by_side, None)
    elif args.left_video is None or args.right_video is None:
        raise UsageError("--left-video and --right-video go together")
    else:
        sources = (args.left_video, args.right_video)
    if args.left is not None or args.right is not None or args.input is not None:
        raise UsageError("Give video flags or image flags (--left/--right/--input), not both")
    return sources


def output_files(args: argparse.Namespace, camera: PredictCamera) -> Callable[[str, int], dict[str, Path]]:
    """The files of pair (or frame) number `index`, `name`, by kind: a benchmark's with `--submission`."""
    if args.submission is None:
        return prediction_files(args.output, args.save_npy, args.focal_length is not None or camera.with_depth, camera)

    def files(name: str, index: int) -> dict[str, Path]:
        return submission_files(args.submission, name, args.output, args.method_name)

    return files


def load_stereo(args: argparse.Namespace, state: Any | None = None):
    """The pipeline of `--model`, with the processor's check of `--resize-scale` / `--max-size`."""
    stereo = load_pipeline(args.model, args.device, args.dtype, args.compile, state)
    with refused_input():  # the processor's rule for the resize flags
        stereo.image_processor.check_resize_options(args.resize_scale, args.max_size)
    return stereo


def predict_command(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf predict`: checks the arguments, plans the outputs, loads the model, runs every pair, reports.

    Returns:
        0 when every pair was written, 1 when some failed.

    Raises:
        UsageError, InputError: the arguments, inputs or model were refused before anything was written (`vitas-hf`
            exits 2).
    """
    with refused_input():
        check_depth_camera(args.focal_length, args.baseline, names=("--focal-length", "--baseline"))
    if args.output.exists() and not args.output.is_dir():
        raise UsageError(f"--output {args.output} exists and is not a folder")
    check_device(args.device)
    check_model_source(args.model, "--model")
    camera = camera_from_arguments(args)
    options = predict_options(args)
    if any(getattr(args, flag) is not None for flag in VIDEO_FLAGS):
        files = output_files(args, camera)
        plan = plan_video(*video_sources(args), args.output, files, args.overwrite, args.skip_existing)
        check_writable(args.output)
        return run_video(plan, load_stereo(args), camera, options)
    pairs = find_pairs(args)
    outputs = plan_pair_outputs(
        pairs, output_files(args, camera), args.overwrite or args.skip_existing, remedy=RESUME_REMEDY
    )
    state = launched_state()  # several processes: each runs its share of the pairs
    check_writable(args.output)
    mine, skipped = share_pairs(outputs, args.skip_existing, state)
    stereo = load_stereo(args, state)
    args.output.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    show_progress = state is None or state.is_local_main_process
    failed, iterations = run_pairs(stereo, mine, camera, options, args.submission, show_progress)
    seconds = time.perf_counter() - started
    summary = PredictSummary(len(mine) - len(failed), failed, skipped, seconds, iterations=iterations)
    return report(gather_summary(state, summary), outputs, args.output, args.submission, state)


__all__ = [
    "add_camera_arguments",
    "add_video_arguments",
    "camera_from_arguments",
    "check_device",
    "find_pairs",
    "load_stereo",
    "output_files",
    "predict_command",
    "predict_command_parser",
    "predict_options",
    "video_sources",
]
