"""
Serve the browser app: `vitas-hf app [--model M] [--host H] [--port P] [--share]`.

The page takes a left and a right image (or one side-by-side image), an optional camera (a calibration file, which
also rectifies an unrectified pair, or a focal length and a baseline) and the options; it shows the coloured
disparity, the left-right check, depth and an interactive point cloud, and offers the PFM, the 16-bit PNG and the
PLY. It runs offline with the shipped model; everything it writes goes into a temporary folder, removed when it stops
(Ctrl-C). Needs Gradio: `pip install vitas-hf[app]`. See docs/app.md.
"""

from __future__ import annotations

import argparse
import importlib.util

from ..errors import UsageError
from ..shipped_model import SHIPPED_MODEL, SHIPPED_MODEL_NAME
from .arguments import check_model_source, positive_int
from .predict import check_device


def app_command_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds `vitas-hf app` and its flags to `subparsers`."""
    parser = subparsers.add_parser("app", help=__doc__.strip().splitlines()[0], description=__doc__)
    parser.add_argument(
        "--model",
        default=str(SHIPPED_MODEL),
        help=f"saved model folder or Hub id (default: the shipped {SHIPPED_MODEL_NAME}, offline)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this machine)")
    parser.add_argument("--port", type=positive_int, help="port to listen on (default: the first free one from 7860)")
    parser.add_argument(
        "--share", action="store_true", help="also open a temporary public link through Gradio's share servers"
    )
    parser.add_argument("--device", help="torch device, e.g. cpu or cuda:0 (default: the first GPU, else CPU)")
    parser.set_defaults(run=app_command)
    return parser


def app_command(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf app` until interrupted; returns 0.

    Raises:
        UsageError: Gradio is not installed, the model is neither a folder nor a Hub id, or no such device
            (`vitas-hf` exits 2).
        ModelFileError: the model cannot be loaded (exit 2).
    """
    if importlib.util.find_spec("gradio") is None:
        raise UsageError("the app needs Gradio: pip install 'vitas-hf[app]'")
    check_model_source(args.model, "--model")
    check_device(args.device)
    from ..app.interface import launch  # imports Gradio: only when the app runs

    launch(args.model, args.host, args.port, args.share, args.device)
    return 0


__all__ = ["app_command", "app_command_parser"]
