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

import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .data.io import partial_path, read_image, read_pfm, remove_partial_files
from .disparity import valid_disparity_mask
from .errors import OutputFileError, VideoFileError
from .memory import InsufficientMemoryError
from .outputs import RESUME_REMEDY, completed, plan_outputs, remove_partial_outputs
from .predict import PredictOptions, write_outputs
from .predict_camera import PredictCamera
from .visualization import MAX_DISPARITY_PERCENTILE, colorize_disparity
from .warm_start import VideoWarmStart

MOVIE_NAME = "disparity.mp4"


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
    """
    A video run: the stream, the frames' names and output files (by kind), the output folder, the movie's path, and
    `done`, how many frames from the first on have all their files already (with `skip_existing`; else 0).
    """

    video: StereoVideo
    names: list[str]
    frame_outputs: list[dict[str, Path]]
    output: Path
    movie: Path
    done: int = 0


def plan_video(
    left: Path,
    right: Path | None,
    output: Path,
    files: Callable[[str, int], dict[str, Path]],
    overwrite: bool = False,
    skip_existing: bool = False,
) -> VideoPlan:
    """
    Opens the videos `left` and `right` (or the side-by-side video `left`, `right` None) and names every output in
    `output`: frame `index`, named `<video>_<index:06d>`, gets `files(name, index)`, the run `disparity.mp4`. With
    `skip_existing` a killed run's frames are kept (see [`run_video`]); the temporary files it left are removed.

    Raises:
        VideoFileError: a video cannot be read, or the two do not make a pair.
        OutputFileError: an output would replace an input or, without `overwrite` or `skip_existing`, an existing
            file.
    """
    video = StereoVideo(left, right)
    names = [f"{video.name}_{index:06d}" for index in range(video.frame_count)]
    movie = output / MOVIE_NAME
    try:
        frame_outputs = plan_outputs(names, files, video.sources, overwrite or skip_existing, [movie], RESUME_REMEDY)
    except OutputFileError:
        video.close()
        raise
    outputs = dict(enumerate(frame_outputs))
    done = 0
    if skip_existing:
        kept = set(completed(outputs))
        done = next((index for index in range(len(names)) if index not in kept), len(names))
    remove_partial_outputs(outputs)
    remove_partial_files(movie)
    return VideoPlan(video, names, frame_outputs, output, movie, done)


def first_batch_scale(plan: VideoPlan, batch_size: int) -> float:
    """The whole video's colour scale: the 99th percentile of the first batch's valid disparities."""
    disparities = np.concatenate(
        [read_pfm(paths["pfm"]).ravel() for paths in plan.frame_outputs[: min(batch_size, len(plan.frame_outputs))]]
    )
    return movie_scale(disparities)


def movie_scale(disparities: np.ndarray) -> float:
    valid = disparities[valid_disparity_mask(disparities)]
    return float(np.percentile(valid, MAX_DISPARITY_PERCENTILE)) if valid.size else 1.0


def run_video(plan: VideoPlan, stereo, camera: PredictCamera, options: PredictOptions) -> int:
    """
    Predicts every frame pair, writing its files and a frame of `disparity.mp4`; returns 0, or 1 when the stream
    broke off (the frames before stay written), a batch did not fit in memory or a file could not be written.

    With `options.warm_start` the frames run one at a time, each from the previous frame's disparity
    ([`~vitas_hf.warm_start.VideoWarmStart`], with its scene-cut guard).

    The movie is written under a temporary name and renamed when it holds every frame. A resumed run (`plan.done`
    frames there) starts at the first frame missing: the frames before go into the movie from their `_color.png`,
    on the colour scale of the first batch (from its PFMs), so that the movie is the one an unbroken run writes; a
    run killed inside the first batch (and without `--max-disparity`) starts afresh.
    """
    kwargs = options.pipeline_kwargs(camera)
    warm_start = VideoWarmStart(options.scene_cut) if options.warm_start else None
    batch_size = 1 if options.warm_start else options.batch_size  # a warm start waits for the frame before
    iterations, started_warm = [], []  # per frame predicted: the iterations it used (auto), whether it started warm
    plan.output.mkdir(parents=True, exist_ok=True)
    count = plan.video.frame_count
    start = plan.done if options.max_disparity is not None or plan.done >= min(options.batch_size, count) else 0
    temporary = partial_path(plan.movie)
    writer = cv2.VideoWriter(str(temporary), cv2.VideoWriter_fourcc(*"mp4v"), plan.video.fps, plan.video.size)
    scale = options.max_disparity
    frames = iter(plan.video)
    written = 0
    try:
        if start:
            print(f"resuming at frame {start} of {count} (the {start} before are there)")
            if scale is None:
                scale = first_batch_scale(plan, options.batch_size)
            for paths, _ in zip(plan.frame_outputs[:start], frames, strict=False):
                writer.write(cv2.cvtColor(read_image(paths["color"]), cv2.COLOR_RGB2BGR))
                written += 1
        with tqdm(total=count, initial=written, desc="predict", unit="frame") as progress:
            while written < count:
                views = []
                for left, right in frames:
                    views.append(camera.prepare(plan.names[written + len(views)], left, right))
                    if len(views) == batch_size:
                        break
                if warm_start is None:
                    results = stereo(views, batch_size=len(views), **kwargs)
                else:
                    results = [warm_start(stereo, *view, **kwargs) for view in views]
                    started_warm.extend(result["warm_start"] for result in results)
                iterations.extend(int(r["iterations_used"]) for r in results if r.get("iterations_used") is not None)
                if scale is None:  # one colour scale for the whole video, from its first frames
                    scale = movie_scale(np.concatenate([r["predicted_disparity"].numpy().ravel() for r in results]))
                for (left, _), result in zip(views, results, strict=True):
                    result["disparity"] = colorize_disparity(result["predicted_disparity"], scale, options.colormap)
                    camera.complete(plan.names[written], result, left)
                    write_outputs(result, plan.frame_outputs[written], camera)
                    writer.write(cv2.cvtColor(np.asarray(result["disparity"]), cv2.COLOR_RGB2BGR))
                    written += 1
                progress.update(len(views))
    except (VideoFileError, InsufficientMemoryError, OSError) as error:
        print(f"vitas-hf predict: {error}", file=sys.stderr)
    finally:
        writer.release()
        plan.video.close()
        if written == count:
            os.replace(temporary, plan.movie)
        temporary.unlink(missing_ok=True)
    line = f"{written} of {count} frames written (outputs and {plan.movie.name} in {plan.output})"
    if iterations:
        line += f", iterations per frame {sum(iterations) / len(iterations):.1f} (auto)"
    if started_warm:  # the first frame predicted has no frame before it to start from
        cuts = len(started_warm) - 1 - sum(started_warm)
        line += f", {sum(started_warm)} frames started warm, {cuts} scene change(s) started cold"
    print(line)
    return 0 if written == count else 1


__all__ = ["MOVIE_NAME", "StereoVideo", "VideoPlan", "first_batch_scale", "movie_scale", "plan_video", "run_video"]
