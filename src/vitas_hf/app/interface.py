"""
The app's page in Gradio: [`build_app`] lays it out around one `stereo-matching` pipeline, [`running_app`] serves it
(in a background thread) and [`launch`] serves it until interrupted. This is the only module of vitas-hf that uses
Gradio, and it imports Gradio only in [`build_app`], inside [`temporary_folder`]: Gradio fixes its temporary folder
(`GRADIO_TEMP_DIR`) when imported, and creates a folder there when an app is built.

Everything the app writes (Gradio's uploads and its copies of the outputs, and each request's files) goes into one
temporary folder, removed when the server stops; a request's own files are removed when the next request starts.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from ..camera import BASELINE_UNITS, KITTI_CAMERA_PAIRS
from ..errors import InputError, one_line
from ..hardware import DTYPE_NAMES
from ..modeling_vitastereo import AUTO_ITERATIONS
from ..predict import load_pipeline
from ..shipped_model import SHIPPED_MODEL
from .examples import EXAMPLE_FILES, example_folder
from .prediction import APP_MAX_SIZE, AppOptions, PairInputs, predict_pair

if TYPE_CHECKING:
    import gradio as gr

TITLE = "ViTAStereo: disparity, depth and a point cloud from a stereo pair"
CACHE_CLEANUP = (600, 3600)
"""Gradio's `delete_cache`: every 10 minutes, its cached files older than an hour are removed."""


def image_file(label: str, **kwargs) -> gr.Image:
    """
    Gradio's image input (preview, upload, drag and drop, paste) that hands over the uploaded file's path unread, so
    that vitas-hf reads it (EXIF orientation, 16-bit, gray) and refuses a file that is not an image in its own words
    (Gradio's own reading would fail first, with its own message). The instance's `preprocess` is replaced rather than
    the class subclassed: Gradio writes a `.pyi` stub beside the module of every component class defined.
    """
    import gradio as gr

    image = gr.Image(label=label, type="filepath", **kwargs)
    image.preprocess = lambda payload: None if payload is None else Path(payload.path)
    return image


def _path(value: str | None) -> Path | None:
    return None if value is None else Path(value)


ITERATION_CHOICES = (1, 2, 4, 8, 16, 32)
"""The iteration counts the page offers besides `auto` (any other positive number may be typed)."""


def _iterations(value: str | float | None) -> int | str | None:
    """The Iterations box: `auto`, a positive whole number, or empty (the model's `eval_iterations`)."""
    text = "" if value is None else str(value).strip()
    if text in ("", "nan"):
        return None
    if text == AUTO_ITERATIONS:
        return AUTO_ITERATIONS
    try:
        count = float(text)
    except ValueError:
        count = 0
    if not (count >= 1 and count == int(count)):
        raise InputError(f"Iterations must be {AUTO_ITERATIONS} or a positive whole number, got {text!r}")
    return int(count)


def _number(value: float | None) -> float | None:
    """A `gr.Number` left empty is None (and NaN where a client sends one)."""
    return None if value is None or value != value else value


class RequestFolders:
    """One folder per request under `root`; those of earlier requests (whose files Gradio has copied) are removed."""

    def __init__(self, root: Path):
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def new(self) -> Path:
        for earlier in self.root.iterdir():  # the queue runs one request at a time: earlier ones are done
            shutil.rmtree(earlier, ignore_errors=True)
        return Path(tempfile.mkdtemp(prefix="request-", dir=self.root))


def build_app(stereo, folder: Path) -> gr.Blocks:
    """
    The page: the inputs (a pair, or a side-by-side image; the camera; the options) on the left, the outputs
    (coloured disparity, 3D view, validity, confidence, depth, summary, downloads) on the right. Build it inside
    [`temporary_folder`], so that Gradio's cache is `folder`'s too.

    Args:
        stereo: a `stereo-matching` pipeline.
        folder: where the requests' files go.
    """
    import gradio as gr

    requests = RequestFolders(folder / "requests")
    config = stereo.model.config

    def run(
        left,
        right,
        side_by_side,
        calibration,
        calibration_right,
        focal_length,
        baseline,
        baseline_unit,
        kitti_cameras,
        num_iterations,
        dtype,
        lr_check,
        max_size,
        progress=gr.Progress(),  # noqa: B008 (how Gradio is asked for a progress bar)
    ):
        try:
            inputs = PairInputs(_path(left), _path(right), _path(side_by_side), _path(calibration),
                                _path(calibration_right))  # fmt: skip
            size = _number(max_size)
            options = AppOptions(
                num_iterations=_iterations(num_iterations),
                dtype=dtype,
                lr_check=1.0 if lr_check else None,
                max_size=None if size is None else int(size),
                focal_length=_number(focal_length),
                baseline=_number(baseline),
                baseline_unit=baseline_unit or None,
                kitti_cameras=kitti_cameras or None,
            )
            result = predict_pair(stereo, inputs, options, requests.new(), progress)
        except InputError as error:
            raise gr.Error(one_line(error)) from None
        for warning in result.warnings:
            gr.Warning(warning)
        shown = [gr.Image(image, visible=image is not None) for image in (result.validity, result.depth)]
        shown.insert(1, result.confidence)
        return (result.disparity, str(result.files["glb"]), *shown, result.summary(),
                [str(path) for path in result.downloads])  # fmt: skip

    with gr.Blocks(title="vitas-hf", analytics_enabled=False, delete_cache=CACHE_CLEANUP) as demo:
        gr.Markdown(f"## {TITLE}\nModel: `{Path(str(config._name_or_path)).name or 'ViTAStereo'}`")
        with gr.Row():
            with gr.Column():
                with gr.Tab("Left and right"):
                    with gr.Row():
                        left = image_file("Left image", height=220)
                        right = image_file("Right image", height=220)
                with gr.Tab("Side by side"):
                    side_by_side = image_file("One image, the left view in its left half")
                with gr.Accordion("Camera (optional: depth in metres, rectification)", open=False):
                    calibration = gr.File(label="Calibration (OpenCV, ROS, Kalibr, KITTI, Middlebury calib.txt)")
                    calibration_right = gr.File(label="Its second file (ROS right camera_info, extrinsics.yml)")
                    with gr.Row():
                        focal_length = gr.Number(label="or: focal length (pixels)")
                        baseline = gr.Number(label="and baseline (metres)")
                    with gr.Row():
                        baseline_unit = gr.Dropdown(
                            sorted(BASELINE_UNITS), value=None, label="Baseline unit (OpenCV files)"
                        )
                        kitti_cameras = gr.Dropdown(sorted(KITTI_CAMERA_PAIRS), value=None, label="KITTI camera pair")
                with gr.Row():
                    num_iterations = gr.Dropdown(
                        [AUTO_ITERATIONS, *map(str, ITERATION_CHOICES)],
                        value=str(config.eval_iterations),
                        allow_custom_value=True,
                        label="Iterations (auto: stop when converged)",
                    )
                    dtype = gr.Dropdown(["auto", *DTYPE_NAMES], value="auto", label="dtype")
                    max_size = gr.Number(
                        APP_MAX_SIZE, label="Max size (px; empty: full size)", precision=0, minimum=32
                    )
                lr_check = gr.Checkbox(False, label="Left-right check (validity mask; doubles the time)")
                button = gr.Button("Estimate disparity", variant="primary", elem_id="run")
                example = example_folder()
                if example is not None:
                    gr.Examples(
                        [[str(example / name) for name in EXAMPLE_FILES]],
                        [left, right, calibration],
                        label="Middlebury Motorcycle (with its calib.txt)",
                        elem_id="example",
                    )
            with gr.Column():
                disparity = gr.Image(
                    label="Disparity", type="pil", format="png", interactive=False, elem_id="disparity"
                )
                view = gr.Model3D(label="Point cloud (drag to rotate, scroll to zoom)", height=420,
                                  camera_position=(-90, 90, None), interactive=False, elem_id="view")  # fmt: skip
                summary = gr.Markdown()
                with gr.Row():
                    validity = gr.Image(
                        label="Left-right check (rejected pixels tinted)", type="pil", interactive=False
                    )
                    confidence = gr.Image(
                        label="Confidence (bright: trusted)", type="pil", format="png", interactive=False
                    )
                    depth = gr.Image(label="Depth", type="pil", format="png", interactive=False)
                downloads = gr.File(label="Downloads: PFM, 16-bit PNG, PLY", file_count="multiple", interactive=False)
        button.click(
            run,
            [left, right, side_by_side, calibration, calibration_right, focal_length, baseline, baseline_unit,
             kitti_cameras, num_iterations, dtype, lr_check, max_size],
            [disparity, view, validity, confidence, depth, summary, downloads],
            api_name="predict",
        )  # fmt: skip
    return demo


@contextlib.contextmanager
def temporary_folder() -> Iterator[Path]:
    """A temporary folder that holds Gradio's cache (`GRADIO_TEMP_DIR`, set within) and the requests' files."""
    previous = os.environ.get("GRADIO_TEMP_DIR")
    with tempfile.TemporaryDirectory(prefix="vitas-hf-app-") as root:
        os.environ["GRADIO_TEMP_DIR"] = str(Path(root) / "gradio")
        try:
            yield Path(root)
        finally:
            if previous is None:
                os.environ.pop("GRADIO_TEMP_DIR", None)
            else:
                os.environ["GRADIO_TEMP_DIR"] = previous


@contextlib.contextmanager
def running_app(
    model: str | os.PathLike = SHIPPED_MODEL,
    host: str | None = None,
    port: int | None = None,
    share: bool = False,
    device: str | None = None,
) -> Iterator[gr.Blocks]:
    """
    Serves the app in a background thread while in the block; on leaving, the server stops and the temporary folder
    is removed. The queue runs one request at a time (the model's one device).

    Args:
        model: a saved model folder or a Hub id (default: the shipped model, offline).
        host, port: where to listen (None: Gradio's `GRADIO_SERVER_NAME` / `GRADIO_SERVER_PORT`, else 127.0.0.1 and
            the first free port from 7860).
        share: also open a temporary public link through Gradio's share servers.

    Raises:
        ModelFileError: the model cannot be loaded.
    """
    stereo = load_pipeline(str(model), device)  # a model that cannot be loaded is refused before anything is written
    with temporary_folder() as folder:
        demo = build_app(stereo, folder)
        demo.queue(default_concurrency_limit=1)
        demo.launch(server_name=host, server_port=port, share=share, prevent_thread_lock=True, inbrowser=False)
        try:
            yield demo
        finally:
            demo.close()


def launch(
    model: str | os.PathLike = SHIPPED_MODEL,
    host: str | None = None,
    port: int | None = None,
    share: bool = False,
    device: str | None = None,
) -> None:
    """
    Serves the app (see [`running_app`]) until interrupted: Ctrl-C, or SIGTERM (what `kill` and a Space's stop send),
    turned into a `SystemExit` here so that the server stops and the temporary folder is removed all the same.
    """
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    with running_app(model, host, port, share, device) as demo:
        demo.block_thread()


__all__ = [
    "CACHE_CLEANUP",
    "TITLE",
    "RequestFolders",
    "build_app",
    "image_file",
    "launch",
    "running_app",
    "temporary_folder",
]
