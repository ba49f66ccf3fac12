"""
Stereo video for `vitas-hf predict`: `--left-video L.mp4 --right-video R.mp4`, or `--side-by-side V.mp4` (the left
half of each frame is the left view).

Frames are read as a stream, `--batch-size` pairs at a time, so memory does not grow with the video's length. Each
frame gets the outputs of an image pair, named `<video>_<frame>` (`<video>` the left (or side-by-side) file's stem,
`<frame>` six digits from 000000), and the output folder gets `disparity.mp4`: the colourised disparity at the video's
frame rate, on one colour scale for the whole video (`--max-disparity`, or the 99th percentile of the first batch's
frames), which the per-frame `_color.png` files share.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .disparity import valid_disparity_mask
from .errors import OutputFileError, UsageError, VideoFileError
from .memory import InsufficientMemoryError
from .visualization import MAX_DISPARITY_PERCENTILE, colorize_disparity

MOVIE_NAME = "disparity.mp4"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The video flags of `vitas-hf predict`."""
    video = parser.add_argument_group("video")
    video.add_argument("--left-video", type=Path, help="left camera's video (with --right-video)")
    video.add_argument("--right-video", type=Path, help="right camera's video (with --left-video)")
    video.add_argument("--side-by-side", type=Path, help="one video, left view in the left half of each frame")


def requested(args: argparse.Namespace) -> bool:
    return any(getattr(args, name) is not None for name in ("left_video", "right_video", "side_by_side"))


def _open(path: Path) -> tuple[cv2.VideoCapture, int, float, tuple[int, int]]:
    """A video capture and the video's frame count, frame rate and (width, height)."""
    if not path.is_file():
        raise VideoFileError(f"{path}: no such video file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoFileError(f"{path}: not a readable video")
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    if count <= 0 or min(size) <= 0:
        capture.release()
        raise VideoFileError(f"{path}: not a readable video (no frames)")
    return capture, count, capture.get(cv2.CAP_PROP_FPS) or 25.0, size


class StereoVideo:
    """
    The frame pairs of two videos or of one side-by-side video, read one at a time as (H, W, 3) uint8 RGB.

    Raises:
        ValueError: a video that cannot be read, two videos of different frame counts or sizes, a side-by-side
            video of odd width; while reading, a view that ends early.
    """

    def __init__(self, left: Path, right: Path | None = None):
        self.sources = (left,) if right is None else (left, right)
        self.name = left.stem
        opened = []
        try:
            for path in self.sources:
                opened.append(_open(path))
        except VideoFileError:
            for capture, *_ in opened:
                capture.release()
            raise
        self._captures = [capture for capture, *_ in opened]
        (_, self.frame_count, self.fps, size), *rest = opened
        problem = None
        if rest and rest[0][1] != self.frame_count:
            problem = f"{left} has {self.frame_count} frames but {right} has {rest[0][1]}"
        elif rest and rest[0][3] != size:
            problem = f"{left} is {size[0]}x{size[1]} but {right} is {rest[0][3][0]}x{rest[0][3][1]}"
        elif not rest and size[0] % 2:
            problem = f"{left}: a side-by-side video needs an even width, got {size[0]}"
        if problem is not None:
            self.close()
            raise VideoFileError(problem)
        self.size = size if rest else (size[0] // 2, size[1])

    def close(self) -> None:
        for capture in self._captures:
            capture.release()

    def _read(self, index: int) -> list[np.ndarray]:
        frames = []
        for path, capture in zip(self.sources, self._captures, strict=True):
            ok, frame = capture.read()
            if not ok:
                raise VideoFileError(f"{path} ended at frame {index} of the {self.frame_count} it announced")
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        return frames

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        try:
            for index in range(self.frame_count):
                frames = self._read(index)
                if len(frames) == 2:
                    yield frames[0], frames[1]
                else:
                    width = self.size[0]
                    yield np.ascontiguousarray(frames[0][:, :width]), np.ascontiguousarray(frames[0][:, width:])
        finally:
            self.close()


@dataclass
class VideoPlan:
    """A video run: the stream, the frames' names and output files (by kind), and the colourised movie's path."""

    video: StereoVideo
    names: list[str]
    frame_outputs: list[dict[str, Path]]
    movie: Path


def plan_video(args: argparse.Namespace, camera) -> VideoPlan:
    """
    Opens the video(s) and names every output; refuses (ValueError) before anything is written.
    """
    from .predict import check_outputs, output_paths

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
    video = StereoVideo(*sources)
    with_depth = args.focal_length is not None or camera.with_depth
    names = [f"{video.name}_{index:06d}" for index in range(video.frame_count)]
    frame_outputs = [
        output_paths(name, args.output, args.save_npy, with_depth) | camera.output_paths(name, args.output, index == 0)
        for index, name in enumerate(names)
    ]
    movie = args.output / MOVIE_NAME
    inputs = {path.resolve() for path in video.sources}
    try:
        check_outputs([movie, *(path for paths in frame_outputs for path in paths.values())], inputs, args.overwrite)
    except OutputFileError:
        video.close()
        raise
    return VideoPlan(video, names, frame_outputs, movie)


def run_video(plan: VideoPlan, stereo, camera, args: argparse.Namespace) -> int:
    """
    Predicts every frame pair, writing its files and a frame of `disparity.mp4`; returns 0, or 1 when the stream
    broke off (the frames before stay written) or a batch did not fit in memory.
    """
    from .predict import pipeline_options, write_prediction

    options = pipeline_options(args, camera)
    args.output.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(plan.movie), cv2.VideoWriter_fourcc(*"mp4v"), plan.video.fps, plan.video.size)
    scale = args.max_disparity
    frames = iter(plan.video)
    written = 0
    try:
        with tqdm(total=plan.video.frame_count, desc="predict", unit="frame") as progress:
            while written < plan.video.frame_count:
                views = []
                for left, right in frames:
                    views.append(camera.prepare(plan.names[written + len(views)], left, right))
                    if len(views) == args.batch_size:
                        break
                results = stereo(views, batch_size=len(views), **options)
                if scale is None:  # one colour scale for the whole video, from its first frames
                    disparities = np.concatenate([result["predicted_disparity"].numpy().ravel() for result in results])
                    valid = disparities[valid_disparity_mask(disparities)]
                    scale = float(np.percentile(valid, MAX_DISPARITY_PERCENTILE)) if valid.size else 1.0
                for (left, _), result in zip(views, results, strict=True):
                    paths = plan.frame_outputs[written]
                    result["disparity"] = colorize_disparity(result["predicted_disparity"], scale, args.colormap)
                    camera.complete(plan.names[written], result, left)
                    write_prediction(result, paths)
                    camera.write(result, paths)
                    writer.write(cv2.cvtColor(np.asarray(result["disparity"]), cv2.COLOR_RGB2BGR))
                    written += 1
                progress.update(len(views))
    except (VideoFileError, InsufficientMemoryError) as error:
        print(f"vitas-hf predict: {error}", file=sys.stderr)
    finally:
        writer.release()
        plan.video.close()
    print(f"{written} of {plan.video.frame_count} frames written (outputs and {plan.movie.name} in {args.output})")
    return 0 if written == plan.video.frame_count else 1
