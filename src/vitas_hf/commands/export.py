"""Export a ViTAStereo model for deployment: an ONNX graph or a `torch.export` program, checked against eager.

Either holds the inference path with a fixed number of refinement iterations as one graph: the two padded, normalised views
`pixel_values_left` and `pixel_values_right`, `(batch_size, 3, height, width)` in the model's dtype, in; the
disparity `predicted_disparity`, `(batch_size, height, width)` float32 pixels, out. Batch, height and width are
dynamic, height and width multiples of `config.padding_multiple` (64) from twice that (128; the range is declared
in the program's dynamic-shape constraints, see [`MIN_DYNAMIC_BLOCKS`]); `--static-shapes` fixes them to
`--batch-size` x `--height` x `--width` instead. `--height`/`--width` otherwise only set the example the graph is
traced at.

`--check` runs the written export and eager PyTorch on synthetic stereo scenes ([`scene_inputs`]) at the traced size
and, for a dynamic graph, at a smaller size and at a larger one of another aspect ratio ([`check_sizes`]), and
compares the two disparities with eager's own noise floor: how far eager PyTorch moves when the left view changes in its last
digits ([`check_against_eager`]). The export passes when its difference is within `--tolerance` pixels or within
`--noise-multiple` times that floor: the export computes the same operations in another order, which moves the
output by rounding alone, and the refinement iterations amplify rounding as much for one as for the other; a real fault (a
wrong operation or weight) moves it by far more.

`--quantize int8` (ONNX only, float32 weights) writes a static int8 graph instead ([`~vitas_hf.quantization`]): the float32
graph is traced, then ONNX Runtime quantizes its convolutions and matrix products, calibrated on
`--calibration-pairs` synthetic training scenes at the traced size, the sensitive modules left float32; its
`--check` passes when the mean |int8 - eager float32| is at most `--max-mean-change` pixels at each size.

ONNX export needs `pip install vitas-hf[export]` (onnx, onnxscript; onnxruntime for `--check` and `--quantize`). Existing files are
never replaced without `--overwrite`. Exit code: 0 when written (and, with `--check`, passed), 1 when the check
failed, 2 when nothing was written (one line `vitas-hf export: error: ...`).
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from functools import partial
from pathlib import Path

from ..errors import UsageError
from ..export import (
    CHECK_PACKAGES,
    FORMATS,
    NOISE_MULTIPLE,
    ONNX_PACKAGES,
    NonFiniteReferenceError,
    check_export,
    check_export_options,
    check_sizes,
    export_onnx,
    export_torch_program,
    missing_packages,
    onnxruntime_session,
    run_onnx,
)
from ..hardware import DTYPE_NAMES
from ..modeling_vitastereo import AUTO_ITERATIONS, ViTAStereoModel
from ..outputs import check_writable
from ..quantization import (
    DEFAULT_CALIBRATION_PAIRS,
    MAX_MEAN_CHANGE,
    QUANTIZATIONS,
    calibration_feeds,
    check_quantized,
    quantize_onnx_int8,
)
from .arguments import (
    add_dtype_argument,
    add_num_iterations_argument,
    check_model_source,
    log_progress,
    non_negative_float,
    positive_int,
    refused_input,
)

logger = logging.getLogger(__name__)

MIN_ONNX_OPSET = 18
"""The oldest ONNX opset torch.onnx's exporter translates to; asked for an older one, it warns and writes this one."""


def export_command_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds `vitas-hf export` and its flags to `subparsers`."""
    parser = subparsers.add_parser("export", help=__doc__.splitlines()[0], description=__doc__)
    parser.add_argument("--model", required=True, help="folder of a saved ViTAStereoModel (config.json, weights)")
    parser.add_argument("--format", required=True, choices=FORMATS, help="ONNX graph or torch.export program (.pt2)")
    parser.add_argument("--output", type=Path, required=True, help="file to write")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    parser.add_argument("--height", type=int, default=256, help="traced padded height (checked at, and around)")
    parser.add_argument("--width", type=int, default=512, help="traced padded width (checked at, and around)")
    add_num_iterations_argument(parser, fixed_count=True)
    add_dtype_argument(parser, default="float32", help="dtype of the weights and inputs (fp32, fp16, bf16 too)")
    parser.add_argument("--static-shapes", action="store_true", help="fix batch, height and width")
    parser.add_argument(
        "--batch-size", type=positive_int, default=1, help="batch of a --static-shapes graph and of --check"
    )
    parser.add_argument("--opset", type=int, help="ONNX opset (default: torch's recommended one)")
    parser.add_argument(
        "--check",
        action="store_true",
        help="compare the export with eager PyTorch on synthetic scenes at H x W and (dynamic graphs) at a smaller "
        "and a larger size of another aspect ratio",
    )
    parser.add_argument(
        "--tolerance", type=non_negative_float, default=1e-3, help="--check difference always accepted, in pixels"
    )
    parser.add_argument(
        "--noise-multiple",
        type=non_negative_float,
        default=NOISE_MULTIPLE,
        help="--check difference accepted as a multiple of eager's noise floor (0: the tolerance only)",
    )
    parser.add_argument(
        "--quantize",
        choices=QUANTIZATIONS,
        help="write a static int8 ONNX graph, calibrated on synthetic training scenes (sensitive modules float32)",
    )
    parser.add_argument(
        "--calibration-pairs",
        type=positive_int,
        default=DEFAULT_CALIBRATION_PAIRS,
        help="--quantize: synthetic training scenes (batches of --batch-size) the int8 ranges are calibrated on",
    )
    parser.add_argument(
        "--max-mean-change",
        type=float,
        default=MAX_MEAN_CHANGE,
        help="--quantize --check: mean |int8 - eager float32| accepted at each size, in pixels",
    )
    parser.set_defaults(run=export_command)
    return parser


def check_arguments(args: argparse.Namespace) -> None:
    """Refuses, with a [`UsageError`], what cannot give a checked export, before the model is loaded."""
    check_model_source(args.model, "--model")
    if args.opset is not None and not args.opset >= MIN_ONNX_OPSET:
        raise UsageError(
            f"--opset {args.opset}: torch.onnx translates to opset {MIN_ONNX_OPSET} or later (it would write "
            f"{MIN_ONNX_OPSET} instead)"
        )
    if args.output.exists() and not args.overwrite:
        raise UsageError(f"refusing to overwrite {args.output} (pass --overwrite)")
    if args.output.exists() and not args.output.is_file():
        raise UsageError(f"--output {args.output} is not a file")
    if args.num_iterations == AUTO_ITERATIONS:
        raise UsageError(
            "--num-iterations auto: an exported graph runs a fixed number of refinement iterations (the loop is "
            "unrolled when traced); pass a number, e.g. the model's eval_iterations"
        )
    if args.check and args.format == "onnx" and args.dtype == "bfloat16":
        raise UsageError(
            "--check runs ONNX Runtime's CPU provider, which has no bfloat16 Conv and refuses the graph; check an fp32 "
            "or fp16 export, or run the bf16 file where bfloat16 kernels exist (TensorRT)"
        )
    if args.quantize and args.format != "onnx":
        raise UsageError(f"--quantize {args.quantize} writes an ONNX graph: pass --format onnx")
    if args.quantize and args.dtype != "float32":
        raise UsageError(f"--quantize {args.quantize} quantizes the float32 graph: leave --dtype at float32")
    if not args.max_mean_change > 0:
        raise UsageError(f"--max-mean-change must be a positive number of pixels, got {args.max_mean_change}")
    check_writable(args.output.parent)
    runs_graph = args.check or args.quantize
    needed = ONNX_PACKAGES + (CHECK_PACKAGES if runs_graph else ()) if args.format == "onnx" else ()
    missing = missing_packages(needed)
    if missing:
        raise UsageError(f"--format onnx needs {', '.join(missing)}: pip install 'vitas-hf[export]'")


def write_int8_graph(model: ViTAStereoModel, args: argparse.Namespace, options: dict) -> int:
    """Traces the float32 graph in a temporary folder and writes its static int8 graph to `args.output`, calibrated
    at the traced size; returns how many nodes were quantized."""
    with tempfile.TemporaryDirectory(prefix="vitas-export-", dir=args.output.parent) as work:
        float_graph = export_onnx(model, Path(work) / "float32.onnx", opset_version=args.opset, **options)
        feeds = calibration_feeds(model, args.calibration_pairs, args.batch_size, args.height, args.width)
        return quantize_onnx_int8(float_graph, args.output, feeds)


def export_command(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf export`; returns the exit code (0: written and, with `--check`, passed; 1: the check failed).

    Raises:
        UsageError: the arguments or the model were refused, or the model cannot be exported at that size; nothing
            was written (`vitas-hf` exits 2).
    """
    log_progress()
    check_arguments(args)
    logger.info("loading %s (%s)", args.model, args.dtype)
    with refused_input(f"cannot load a model from {args.model}: "):
        model = ViTAStereoModel.from_pretrained(args.model, dtype=DTYPE_NAMES[args.dtype]).eval()
    multiple = model.config.padding_multiple
    with refused_input():  # the traced size must fit the model's padding
        check_export_options(multiple, args.height, args.width, args.num_iterations, args.static_shapes)
    options = dict(
        height=args.height,
        width=args.width,
        num_iterations=args.num_iterations,
        static_shapes=args.static_shapes,
        batch_size=args.batch_size,
    )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    shapes = (
        f"{args.batch_size}x3x{args.height}x{args.width}" if args.static_shapes else "dynamic batch, height, width"
    )
    if args.quantize:
        num_quantized = write_int8_graph(model, args, options)
        written = f"onnx, int8 ({num_quantized} Conv/MatMul nodes; the sensitive modules float32)"
    elif args.format == "onnx":
        export_onnx(model, args.output, opset_version=args.opset, **options)
        written = f"onnx, {args.dtype}"
    else:
        program = export_torch_program(model, args.output, **options)
        written = f"{args.format}, {args.dtype}"
    print(f"wrote {args.output}: {written}, {shapes}")
    if not args.check:
        return 0
    run_export = partial(run_onnx, onnxruntime_session(args.output)) if args.format == "onnx" else program.module()
    sizes = check_sizes(args.height, args.width, multiple, args.static_shapes)
    if args.quantize:
        checks = check_quantized(run_export, model, sizes, args.batch_size, args.num_iterations, args.max_mean_change)
        for (height, width), check in checks:
            print(
                f"check on a synthetic scene at {args.batch_size}x3x{height}x{width}: mean |int8 - eager float32| = "
                f"{check.mean_change:.3g} px (max {check.max_change:.3g} px); accepted up to {check.bound:g} px: "
                + ("PASSED" if check.passed else "FAILED")
            )
    else:
        try:
            checks = check_export(
                run_export, model, sizes, args.batch_size, args.num_iterations, args.tolerance, args.noise_multiple
            )
        except NonFiniteReferenceError as error:  # eager's own answer overflows the dtype: nothing to compare with
            print(f"check: FAILED: {error}; {args.output} is written but unchecked", file=sys.stderr)
            return 1
        for (height, width), check in checks:
            print(
                f"check on a synthetic scene at {args.batch_size}x3x{height}x{width}: "
                f"max |export - eager| = {check.difference:.3g} px; eager's noise floor {check.noise_floor:.3g} px; "
                f"accepted up to max({check.tolerance:g}, {check.noise_multiple:g} x floor) = {check.bound:.3g} px: "
                + ("PASSED" if check.passed else "FAILED")
            )
    passed = all(check.passed for _, check in checks)
    print(f"check at {len(checks)} size(s): " + ("PASSED" if passed else "FAILED"))
    return 0 if passed else 1


__all__ = ["check_arguments", "export_command", "export_command_parser", "write_int8_graph"]
