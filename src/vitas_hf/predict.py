"""Predict disparity (and depth) for stereo pairs with a ViTAStereo model and write it to files.

Pairs come from `--left L --right R` (two files; two folders, paired by file name; or two globs, paired in sorted
order) or from `--input DIR`, a dataset folder in a known layout: KITTI 2015 (`image_2/`, `image_3/`), KITTI 2012
(`colored_0/`, `colored_1/`), Middlebury or ETH3D (`<scene>/im0.png`, `<scene>/im1.png`, named by scene).

Per pair `<name>`, the output folder gets `<name>_color.png` (colourised disparity), `<name>_disp.png` (KITTI 16-bit
PNG, disparity x 256, 0 where not positive), `<name>_disp.pfm` (float32), with `--save-npy` also `<name>_disp.npy`,
and with `--focal-length` and `--baseline` (or `--calibration`) also `<name>_depth.pfm` (metres; and `.npy`). The
camera flags (`--calibration`, `--lr-check`, `--save-ply`) are in `predict_camera`, video input in `video`. Existing
files are never replaced without `--overwrite` (`--skip-existing` keeps the pairs whose files are all there and
redoes the others), and input files never; every file is written under a temporary name and renamed, so a killed run
leaves none half-written. `--submission kitti2015|kitti2012|middlebury|eth3d` writes a benchmark's test set in its
server's layout instead, and a zip of it ([`~vitas_hf.submission`]). Under `accelerate launch -m vitas_hf.cli
predict ...` the pairs are shared between the processes ([`~vitas_hf.processes`]). An unreadable pair is reported
and skipped. Exit code: 0 when every pair was written, 1 when some failed, 2 when the arguments were refused before
running (one
line `vitas-hf predict: error: ...`).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import predict_camera, video
from .camera import CalibrationError
from .cli import check_model_source, refused_input
from .data.io import read_image, write_atomically, write_kitti_disparity, write_pfm
from .disparity import check_depth_camera
from .errors import ImageFileError, ImagePairingError, InputError, OutputFileError, UsageError
from .memory import InsufficientMemoryError
from .predict_camera import PredictCamera
from .processes import PredictSummary, gather_summary, launched_state, share_of
from .visualization import COLORMAPS, DEFAULT_COLORMAP

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
GLOB_CHARACTERS = frozenset("*?[")
MAX_LISTED = 10


@dataclass(frozen=True)
class StereoPairFiles:
    """One stereo pair on disk and the name its outputs get."""

    name: str
    left: Path
    right: Path


def _listing(paths: list) -> str:
    shown = ", ".join(str(path) for path in paths[:MAX_LISTED])
    return shown + (f" and {len(paths) - MAX_LISTED} more" if len(paths) > MAX_LISTED else "")


def _images_in(folder: Path) -> list[Path]:
    return sorted(path for path in folder.iterdir() if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES)


def _output_names(lefts: list[Path]) -> list[str]:
    """File stems, or, where stems repeat, the paths below the common folder joined by `_` (`a/im0.png` -> `a_im0`)."""
    stems = [path.stem for path in lefts]
    if len(set(stems)) == len(stems):
        return stems
    common = Path(os.path.commonpath([path.resolve().parent for path in lefts]))
    return ["_".join(path.resolve().relative_to(common).with_suffix("").parts) for path in lefts]


def pair_folders(left_folder: Path, right_folder: Path) -> list[StereoPairFiles]:
    """Pairs the images of two folders by file name; every left image needs its right image."""
    lefts = _images_in(left_folder)
    if not lefts:
        raise ImagePairingError(f"No images ({', '.join(IMAGE_SUFFIXES)}) in {left_folder}")
    unmatched = [path.name for path in lefts if not (right_folder / path.name).is_file()]
    if unmatched:
        raise ImagePairingError(f"No right image in {right_folder} for {_listing(unmatched)}")
    return [StereoPairFiles(left.stem, left, right_folder / left.name) for left in lefts]


def pair_globs(left_pattern: str, right_pattern: str) -> list[StereoPairFiles]:
    """Pairs the files two glob patterns match, in sorted order; both must match equally many."""
    lefts, rights = (
        sorted(Path(path) for path in glob.glob(pattern) if os.path.isfile(path))
        for pattern in (left_pattern, right_pattern)
    )
    if not lefts:
        raise ImagePairingError(f"No files match {left_pattern}")
    if len(lefts) != len(rights):
        raise ImagePairingError(f"{left_pattern} matches {len(lefts)} files but {right_pattern} matches {len(rights)}")
    names = _output_names(lefts)
    return [StereoPairFiles(name, left, right) for name, left, right in zip(names, lefts, rights, strict=True)]


def pair_arguments(left: str, right: str) -> list[StereoPairFiles]:
    """Pairs from `--left` and `--right`: two files, two folders or two glob patterns."""
    if GLOB_CHARACTERS & set(left) or GLOB_CHARACTERS & set(right):
        return pair_globs(left, right)
    left_path, right_path = Path(left), Path(right)
    for path in (left_path, right_path):
        if not path.exists():
            raise ImagePairingError(f"{path} does not exist")
    if left_path.is_dir() and right_path.is_dir():
        return pair_folders(left_path, right_path)
    if left_path.is_file() and right_path.is_file():
        return [StereoPairFiles(left_path.stem, left_path, right_path)]
    raise ImagePairingError(f"--left and --right must both be files, both folders or both globs ({left}, {right})")


def pair_dataset(folder: Path) -> list[StereoPairFiles]:
    """Pairs of a dataset folder in a known layout (see the module docstring), as the dataset layouts name them."""
    from .data.layouts import KITTI_FOLDERS, SCENE_VIEWS  # only here: importing `datasets` delays every command

    if not folder.is_dir():
        raise ImagePairingError(f"{folder} is not a folder")
    folder_layouts = [KITTI_FOLDERS[year][:2] for year in (2015, 2012)]  # one folder per view, paired by file name
    for left_name, right_name in folder_layouts:
        if (folder / left_name).is_dir() and (folder / right_name).is_dir():
            return pair_folders(folder / left_name, folder / right_name)
    scenes = (
        [folder]
        if (folder / SCENE_VIEWS[0]).is_file()
        else sorted(p.parent for p in folder.glob(f"*/{SCENE_VIEWS[0]}"))
    )
    if not scenes:
        layouts = ", ".join(f"{left}/ + {right}/" for left, right in folder_layouts)
        raise ImagePairingError(
            f"No known stereo layout in {folder} (looked for {layouts}, */{' + */'.join(SCENE_VIEWS)})"
        )
    unmatched = [scene / SCENE_VIEWS[1] for scene in scenes if not (scene / SCENE_VIEWS[1]).is_file()]
    if unmatched:
        raise ImagePairingError(f"Missing right views: {_listing(unmatched)}")
    return [StereoPairFiles(scene.resolve().name, scene / SCENE_VIEWS[0], scene / SCENE_VIEWS[1]) for scene in scenes]


def output_paths(name: str, output: Path, save_npy: bool, with_depth: bool) -> dict[str, Path]:
    """The files written for one pair, by kind."""
    paths = {
        "color": output / f"{name}_color.png",
        "kitti": output / f"{name}_disp.png",
        "pfm": output / f"{name}_disp.pfm",
    }
    if save_npy:
        paths["npy"] = output / f"{name}_disp.npy"
    if with_depth:
        paths["depth_pfm"] = output / f"{name}_depth.pfm"
        if save_npy:
            paths["depth_npy"] = output / f"{name}_depth.npy"
    return paths


def write_prediction(result: dict, paths: dict[str, Path]) -> None:
    """Writes one pipeline result to the files `output_paths` named, each one atomically."""
    disparity = result["predicted_disparity"].numpy()
    write_atomically(paths["color"], result["disparity"].save)
    write_atomically(paths["kitti"], lambda path: write_kitti_disparity(path, disparity))
    write_atomically(paths["pfm"], lambda path: write_pfm(path, disparity))
    if "npy" in paths:
        write_atomically(paths["npy"], lambda path: np.save(path, disparity))
    if "depth_pfm" in paths:
        depth = result["depth"].numpy()
        write_atomically(paths["depth_pfm"], lambda path: write_pfm(path, depth))
        if "depth_npy" in paths:
            write_atomically(paths["depth_npy"], lambda path: np.save(path, depth))


def _load_pair(pair: StereoPairFiles) -> tuple[np.ndarray, np.ndarray]:
    left, right = read_image(pair.left), read_image(pair.right)
    if left.shape != right.shape:
        raise ImageFileError(
            f"{pair.left} is {left.shape[0]}x{left.shape[1]} but {pair.right} is {right.shape[0]}x{right.shape[1]}"
        )
    return left, right


SHIPPED_MODEL_NAME = "vitastereo-small-synthetic"


def shipped_model_path() -> Path:
    """
    The folder of the model that ships with vitas-hf, the default of `--model`: `vitas_hf/models/<name>` in an
    installed wheel (package data), else `models/<name>` of the source checkout this package runs from.
    """
    package = Path(__file__).resolve().parent
    installed = package / "models" / SHIPPED_MODEL_NAME
    return installed if installed.is_dir() else package.parents[1] / "models" / SHIPPED_MODEL_NAME


SHIPPED_MODEL = shipped_model_path()
"""The shipped model's folder (see [`shipped_model_path`])."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `vitas-hf predict` flags."""
    parser.add_argument(
        "--model",
        default=str(SHIPPED_MODEL),
        help="folder of a saved ViTAStereoModel (config.json, weights); default: the model shipped with vitas-hf "
        f"({SHIPPED_MODEL_NAME}, trained on synthetic scenes, see its model card)",
    )
    parser.add_argument("--left", help="left image, folder of left images, or glob pattern (quote it)")
    parser.add_argument("--right", help="right image, folder of right images, or glob pattern (quote it)")
    parser.add_argument("--input", type=Path, help="dataset folder: KITTI 2015/2012, Middlebury or ETH3D layout")
    parser.add_argument("--output", type=Path, required=True, help="folder to write the predictions into")
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true", help="replace existing output files")
    existing.add_argument(
        "--skip-existing",
        action="store_true",
        help="resume: keep the pairs whose output files are all there, redo the others",
    )
    parser.add_argument(
        "--submission",
        choices=("kitti2015", "kitti2012", "middlebury", "eth3d"),
        help="write the benchmark's test set (--input: its test folder) in its server's layout, and <output>.zip",
    )
    parser.add_argument(
        "--method-name", default="ViTAStereo", help="--submission middlebury: the METHOD in file names"
    )
    parser.add_argument("--allow-partial", action="store_true", help="--submission: run with test frames missing")
    parser.add_argument("--save-npy", action="store_true", help="also write float32 .npy files")
    parser.add_argument(
        "--num-iterations",
        type=int,
        help="refinement iterations of the back end (default: the model's eval_iterations)",
    )
    resize = parser.add_mutually_exclusive_group()
    resize.add_argument("--max-size", type=int, help="shrink pairs whose longer side is larger than this")
    resize.add_argument("--resize-scale", type=float, help="resize pairs by this factor before the model")
    parser.add_argument("--device", help="torch device, e.g. cpu or cuda:0 (default: the first GPU, else CPU)")
    parser.add_argument(
        "--dtype",
        choices=("auto", "float32", "bfloat16", "float16"),
        default="auto",
        help="compute dtype; auto: bfloat16 where the device computes it natively (CUDA, CPUs with AMX or AVX-512 "
        "BF16), float32 elsewhere",
    )
    parser.add_argument("--batch-size", type=int, default=1, help="pairs per forward pass")
    parser.add_argument(
        "--memory-limit",
        type=float,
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
    predict_camera.add_arguments(parser)
    video.add_arguments(parser)


def _find_pairs(args: argparse.Namespace) -> list[StereoPairFiles]:
    if args.submission is not None:
        from .submission import check_method_name, find_test_pairs

        if args.input is None or args.left is not None or args.right is not None:
            raise UsageError("--submission needs --input (the benchmark's test folder), not --left / --right")
        check_method_name(args.method_name)
        return find_test_pairs(args.submission, args.input, args.allow_partial)
    if args.input is not None:
        if args.left is not None or args.right is not None:
            raise UsageError("Give --input, or --left and --right, not both")
        pairs = pair_dataset(args.input)
    elif args.left is not None and args.right is not None:
        pairs = pair_arguments(args.left, args.right)
    else:
        raise UsageError("Give --left and --right, or --input")
    names = [pair.name for pair in pairs]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise OutputFileError(f"Pairs would write to the same output names: {_listing(repeated)}")
    return pairs


def _check_device(device: str | None) -> None:
    """Refuses a `--device` that is no torch device or that this machine does not have."""
    if device is None:
        return
    import torch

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


def _check_options(args: argparse.Namespace) -> None:
    with refused_input():
        check_depth_camera(args.focal_length, args.baseline, names=("--focal-length", "--baseline"))
    for flag in ("batch_size", "num_iterations", "max_size", "resize_scale", "memory_limit"):
        value = getattr(args, flag)
        if value is not None and not value > 0:
            raise UsageError(f"--{flag.replace('_', '-')} must be positive, got {value}")
    if args.output.exists() and not args.output.is_dir():
        raise UsageError(f"--output {args.output} exists and is not a folder")


def plan_outputs(args: argparse.Namespace, camera: PredictCamera) -> dict[StereoPairFiles, dict[str, Path]]:
    """
    Pairs the inputs; returns each pair's output files, by kind.

    Raises:
        ValueError: a pair that cannot be formed, outputs that would replace an input image, or (without
            `--overwrite`) existing outputs.
    """
    pairs = _find_pairs(args)
    if args.submission is not None:  # the benchmark's files, nothing else
        from .submission import submission_files

        outputs = {pair: submission_files(args.submission, pair.name, args.output, args.method_name) for pair in pairs}
    else:
        with_depth = args.focal_length is not None or camera.with_depth
        outputs = {
            pair: output_paths(pair.name, args.output, args.save_npy, with_depth)
            | camera.output_paths(pair.name, args.output, first=index == 0)
            for index, pair in enumerate(pairs)
        }
    inputs = {path.resolve() for pair in pairs for path in (pair.left, pair.right)}
    paths = [path for paths in outputs.values() for path in paths.values()]
    check_outputs(paths, inputs, args.overwrite or args.skip_existing)
    return outputs


def share_pairs(
    outputs: dict[StereoPairFiles, dict[str, Path]], args: argparse.Namespace, state
) -> tuple[dict[StereoPairFiles, dict[str, Path]], int]:
    """
    This process's pairs to run (all of them on one process) and how many pairs the run skips: with
    `--skip-existing`, those whose files are all there. The temporary files of a killed run are removed first, and
    under several processes every process has planned before any writes.
    """
    done = [pair for pair, paths in outputs.items() if args.skip_existing and all(p.exists() for p in paths.values())]
    if state is None or state.is_main_process:
        for path in (path for paths in outputs.values() for path in paths.values()):
            for stale in path.parent.glob(f".{glob.escape(path.stem)}.partial-*{path.suffix}"):
                stale.unlink()  # left by a killed run
    if state is not None:
        state.wait_for_everyone()
    mine = share_of(state, [pair for pair in outputs if pair not in done])
    return {pair: outputs[pair] for pair in mine}, len(done)


def check_outputs(paths: list[Path], inputs: set[Path], overwrite: bool) -> None:
    """Refuses outputs that would replace an input, or existing files without `--overwrite`."""
    clobbered = [path for path in paths if path.resolve() in inputs]
    if clobbered:
        raise OutputFileError(f"outputs would replace input images: {_listing(clobbered)}")
    existing = [path for path in paths if path.exists()]
    if existing and not overwrite:
        raise OutputFileError(f"refusing to overwrite {_listing(existing)} (pass --overwrite)")


def load_pipeline(args: argparse.Namespace, state=None):
    """
    The `stereo-matching` pipeline of `--model` on `--device` (by default, under several processes, the process's
    own device), its repeated blocks compiled with `--compile`.

    Raises:
        ValueError: the model cannot be loaded, or the processor refuses `--resize-scale` / `--max-size`.
    """
    from transformers import AutoModel, pipeline

    from . import hardware

    try:
        # Loaded here, not by the pipeline: its loader would wrap the error (e.g. a truncated weights file, named by
        # from_pretrained) in a listing of each class it tried, with their tracebacks.
        model = AutoModel.from_pretrained(args.model)
        device = args.device if args.device is not None or state is None else state.device
        stereo = pipeline("stereo-matching", model=model, image_processor=args.model, device=device)
    except (OSError, ValueError) as error:
        where = "" if Path(args.model).exists() else " (no such local folder; Hub ids need a network connection)"
        raise UsageError(f"cannot load a model from {args.model}{where}: {error}") from None
    with refused_input():
        stereo.image_processor.check_resize_options(args.resize_scale, args.max_size)
    if args.dtype == "auto" and (state is None or state.is_main_process):
        print(hardware.describe_auto_dtype(stereo.device))
    if args.compile:
        stereo.model.compile_repeated_blocks()
    return stereo


def pipeline_options(args: argparse.Namespace, camera: PredictCamera) -> dict:
    """The pipeline's keyword arguments for every pass of this run."""
    options = {
        name: getattr(args, name)
        for name in ("num_iterations", "max_size", "resize_scale", "focal_length", "baseline", "max_disparity")
        if getattr(args, name) is not None
    }
    if args.memory_limit is not None:
        options["memory_limit"] = args.memory_limit * 2**30
    return options | camera.pipeline_options() | {"dtype": args.dtype, "colormap": args.colormap}


def run_pairs(
    stereo,
    outputs: dict[StereoPairFiles, dict[str, Path]],
    camera: PredictCamera,
    args: argparse.Namespace,
    show_progress: bool = True,
) -> list[str]:
    """Predicts and writes every pair, `--batch-size` at a time; returns the names of the pairs that failed."""
    options = pipeline_options(args, camera)
    args.output.mkdir(parents=True, exist_ok=True)
    pairs, failed = list(outputs), []
    with tqdm(total=len(pairs), desc="predict", unit="pair", disable=not show_progress) as progress:
        for start in range(0, len(pairs), args.batch_size):
            batch, views = [], []
            for pair in pairs[start : start + args.batch_size]:
                try:
                    views.append(camera.prepare(pair.name, *_load_pair(pair)))
                    batch.append(pair)
                except (InputError, CalibrationError) as error:  # unreadable images, or not the calibration's size
                    failed.append(pair.name)
                    tqdm.write(f"failed {pair.name}: {error}", file=sys.stderr)
                    progress.update()
            if batch:
                batch_start = time.perf_counter()
                try:
                    results = stereo(views, batch_size=len(batch), **options)
                except InsufficientMemoryError as error:
                    failed.extend(pair.name for pair in batch)
                    tqdm.write(f"failed {_listing([pair.name for pair in batch])}: {error}", file=sys.stderr)
                    progress.update(len(batch))
                    continue
                seconds = (time.perf_counter() - batch_start) / len(batch)  # a submission's time per pair
                for pair, (left, _), result in zip(batch, views, results, strict=True):
                    camera.complete(pair.name, result, left)
                    if args.submission is not None:
                        from .submission import write_submission_files

                        disparity = result["predicted_disparity"].numpy()
                        write_submission_files(args.submission, disparity, seconds, outputs[pair])
                    else:
                        write_prediction(result, outputs[pair])
                        camera.write(result, outputs[pair])
                progress.update(len(batch))
    return failed


def report(
    summary: PredictSummary, outputs: dict[StereoPairFiles, dict[str, Path]], args: argparse.Namespace, state=None
) -> int:
    """
    On the main process: writes a submission's zip (when every pair was written) and prints the run's summary and
    which pairs failed. Returns the exit code (0: all written, 1: some not), on every process.
    """
    if state is None or state.is_main_process:
        if args.submission is not None and not summary.failed:
            from .submission import write_submission_zip

            paths = [path for paths in outputs.values() for path in paths.values()]
            print(f"submission: {write_submission_zip(args.output, paths)}")
        print(f"{summary.line()} (outputs in {args.output})")
        if summary.failed:
            print(f"failed: {_listing(summary.failed)}", file=sys.stderr)
    return 1 if summary.failed else 0


def main(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf predict`: checks the arguments, plans the outputs, loads the model, runs every pair, reports.

    Returns:
        0 when every pair was written, 1 when some failed.

    Raises:
        UsageError: the arguments, inputs or model were refused before anything was written (`vitas-hf` exits 2).
    """
    _check_options(args)
    _check_device(args.device)
    check_model_source(args.model, "--model")
    camera = PredictCamera(args)
    if video.requested(args):
        plan = video.plan_video(args, camera)
        return video.run_video(plan, load_pipeline(args), camera, args)
    outputs = plan_outputs(args, camera)
    state = launched_state()  # several processes: each runs its share of the pairs
    mine, skipped = share_pairs(outputs, args, state)
    stereo = load_pipeline(args, state)
    started = time.perf_counter()
    failed = run_pairs(stereo, mine, camera, args, show_progress=state is None or state.is_local_main_process)
    summary = PredictSummary(len(mine) - len(failed), failed, skipped, time.perf_counter() - started)
    return report(gather_summary(state, summary), outputs, args, state)
