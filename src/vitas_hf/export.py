"""Export a ViTAStereo model for deployment: an ONNX graph or a `torch.export` program, checked against eager.

Either holds the inference path with a fixed number of refinement iterations as one graph ([`ViTAStereoForExport`]):
the two padded, normalised views `pixel_values_left` and `pixel_values_right`, `(batch_size, 3, height, width)` in the
model's dtype, in; the disparity `predicted_disparity`, `(batch_size, height, width)` float32 pixels, out. Batch,
height and width are dynamic, height and width multiples of `config.padding_multiple` (64) from twice that (128; the
range is declared in the program's dynamic-shape constraints, see [`MIN_DYNAMIC_BLOCKS`]); `static_shapes=True`
fixes them to the traced size instead.

[`check_export`] runs an export and eager PyTorch on synthetic stereo scenes ([`scene_inputs`]) at the sizes of
[`check_sizes`] and compares the two disparities with eager's own noise floor: how far eager PyTorch moves when the
left view changes in its last digits ([`check_against_eager`]). An export passes when its difference is within a
tolerance in pixels or within a multiple of that floor: the export computes the same operations in another order,
which moves the output by rounding alone, and the refinement iterations amplify rounding as much for one as for the
other; a real fault (a wrong operation or weight) moves it by far more.

ONNX export needs `pip install vitas-hf[export]` (onnx, onnxscript; onnxruntime to run the graph). The command is
`vitas-hf export` ([`~vitas_hf.commands.export`]).
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.export import Dim, ExportedProgram

from .data.io import write_atomically
from .image_processing_vitastereo import ViTAStereoImageProcessor
from .modeling_vitastereo import ViTAStereoModel

if TYPE_CHECKING:
    import onnx_ir  # installed with onnxscript

logger = logging.getLogger(__name__)

FORMATS = ("onnx", "torch-export")
INPUT_NAMES = ("pixel_values_left", "pixel_values_right")
OUTPUT_NAMES = ("predicted_disparity",)
ONNX_PACKAGES = ("onnx", "onnxscript")
CHECK_PACKAGES = ("onnxruntime",)
DYNAMIC_EXAMPLE_BATCH_SIZE = 2  # a traced size of 1 would be specialised: the example batch of a dynamic graph
MIN_DYNAMIC_BLOCKS = 2
"""A dynamic graph's smallest height and width, in `config.padding_multiple`s (128 px). At one multiple (64 px) the
coarsest CAM level (1/32, two windows per axis) has one-pixel windows, which eager PyTorch attends without the Swin
shift; a graph traced at 128 px or more holds the shifted branch only, so the program's constraints start at two."""
NOISE_FLOOR_SCALE = 1e-6
"""The relative change of the left view that measures eager's noise floor (in float16 / bfloat16: their epsilon)."""
NOISE_MULTIPLE = 2.0
"""`--check` passes an export whose difference from eager is within this many times eager's noise floor."""


class NonFiniteReferenceError(ValueError):
    """Eager PyTorch's disparity, the reference of a check, is not finite: the model overflows its dtype."""


class ViTAStereoForExport(nn.Module):
    """
    The inference path of a [`ViTAStereoModel`] with a fixed number of refinement iterations, as a module of tensors only:
    `(left, right)`, each `(batch_size, 3, height, width)`, to the `(batch_size, height, width)` disparity.
    """

    def __init__(self, model: ViTAStereoModel, num_iterations: int | None = None):
        super().__init__()
        self.model = model
        self.num_iterations = model.config.eval_iterations if num_iterations is None else num_iterations

    def forward(self, pixel_values_left: torch.Tensor, pixel_values_right: torch.Tensor) -> torch.Tensor:
        return self.model(
            pixel_values_left, pixel_values_right, num_iterations=self.num_iterations, return_dict=True
        ).predicted_disparity


def missing_packages(names: tuple[str, ...]) -> list[str]:
    """The packages of `names` that cannot be imported."""
    return [name for name in names if importlib.util.find_spec(name) is None]


def example_inputs(
    model: ViTAStereoModel, batch_size: int, height: int, width: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A random normalised pair `(batch_size, 3, height, width)` in the model's dtype and on its device; the right
    view is the left one shifted by 8 pixels."""
    generator = torch.Generator().manual_seed(seed)
    left = torch.randn(batch_size, 3, height, width, generator=generator)
    right = torch.roll(left, shifts=-8, dims=-1)
    return left.to(model.device, model.dtype), right.to(model.device, model.dtype)


def scene_inputs(
    model: ViTAStereoModel, batch_size: int, height: int, width: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthetic stereo scenes ([`SyntheticStereoGenerator`], seeds `seed`, `seed + 1`, ...) of `height` x `width`,
    prepared by [`ViTAStereoImageProcessor`] as a real pair is: `(batch_size, 3, height, width)` each, normalised, in
    the model's dtype and on its device."""
    from .data.synthetic import SyntheticSceneConfig, SyntheticStereoGenerator  # only here: it imports `datasets`

    generator = SyntheticStereoGenerator(SyntheticSceneConfig(height=height, width=width))
    scenes = [generator.render(seed + index) for index in range(batch_size)]
    inputs = ViTAStereoImageProcessor(do_resize=False, pad_multiple=model.config.padding_multiple)(
        [scene.left for scene in scenes], [scene.right for scene in scenes], return_tensors="pt"
    )
    return tuple(inputs[name].to(model.device, model.dtype) for name in INPUT_NAMES)


@dataclass(frozen=True)
class ExportCheck:
    """
    An export against eager PyTorch on one pair, in pixels.

    Attributes:
        difference: max |export - eager|.
        noise_floor: max |eager(left * (1 + scale), right) - eager(left, right)|, `scale` = [`NOISE_FLOOR_SCALE`]
            (float32) or the dtype's epsilon: what rounding alone moves.
        tolerance: the difference always accepted.
        noise_multiple: the difference accepted as a multiple of `noise_floor`.
    """

    difference: float
    noise_floor: float
    tolerance: float
    noise_multiple: float = NOISE_MULTIPLE

    @property
    def bound(self) -> float:
        """The largest accepted difference: `max(tolerance, noise_multiple * noise_floor)`."""
        return max(self.tolerance, self.noise_multiple * self.noise_floor)

    @property
    def passed(self) -> bool:
        return self.difference <= self.bound


def eager_noise_floor(module: nn.Module, left: torch.Tensor, right: torch.Tensor, eager: torch.Tensor) -> float:
    """
    What rounding alone moves eager PyTorch's disparity on this pair: max |module(left * (1 + scale), right) -
    eager|, `eager` = `module(left, right)` (B, H, W), `scale` = [`NOISE_FLOOR_SCALE`] or the dtype's epsilon.
    """
    scale = max(NOISE_FLOOR_SCALE, torch.finfo(left.dtype).eps)
    with torch.no_grad():
        perturbed = module(left * (1 + scale), right).float()
    return (perturbed - eager.float()).abs().max().item()


def check_against_eager(
    run_export: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    model: ViTAStereoModel,
    left: torch.Tensor,
    right: torch.Tensor,
    num_iterations: int | None = None,
    tolerance: float = 1e-3,
    noise_multiple: float = NOISE_MULTIPLE,
) -> ExportCheck:
    """
    Compares `run_export(left, right)` (an export's `(batch_size, height, width)` disparity) with eager PyTorch on
    the same pair, next to eager's noise floor (see [`ExportCheck`]).

    Raises:
        NonFiniteReferenceError: eager PyTorch's own disparity is not finite (a model whose activations overflow
            its dtype, e.g. float16): there is nothing to compare the export with.
    """
    module = ViTAStereoForExport(model.eval(), num_iterations)
    with torch.no_grad():
        eager = module(left, right).float()
        non_finite = ~torch.isfinite(eager)
        if non_finite.any():
            share = non_finite.float().mean().item()
            dtype = str(model.dtype).removeprefix("torch.")
            raise NonFiniteReferenceError(
                f"eager PyTorch's {dtype} disparity is not finite at {share:.0%} of the pixels: the model's "
                f"activations overflow {dtype}, so there is no reference to check the export against (export in "
                "float32 or bfloat16)"
            )
        exported = run_export(left, right).float()
    return ExportCheck(
        difference=(exported - eager).abs().max().item(),
        noise_floor=eager_noise_floor(module, left, right, eager),
        tolerance=tolerance,
        noise_multiple=noise_multiple,
    )


def check_export_options(
    multiple: int, height: int, width: int, num_iterations: int | None = None, static_shapes: bool = False
) -> None:
    """
    The rule for the traced size and iterations of [`export_program`], for a model padding to `multiple`.

    Raises:
        ValueError: a size that is not a positive multiple of `multiple` (for a dynamic graph: from
            [`MIN_DYNAMIC_BLOCKS`] of them), or fewer than one iteration.
    """
    if height <= 0 or width <= 0 or height % multiple or width % multiple:
        raise ValueError(f"height and width must be positive multiples of {multiple}, got {height}x{width}")
    if num_iterations is not None and num_iterations < 1:
        raise ValueError(f"num_iterations must be at least 1, got {num_iterations}")
    minimum = MIN_DYNAMIC_BLOCKS * multiple
    if not static_shapes and min(height, width) < minimum:
        raise ValueError(
            f"a dynamic graph serves heights and widths that are multiples of {multiple} from {minimum}; trace it "
            f"at such a size, not {height}x{width} (or pass --static-shapes for a graph of that size only)"
        )


def export_program(
    model: ViTAStereoModel,
    height: int = 256,
    width: int = 512,
    num_iterations: int | None = None,
    static_shapes: bool = False,
    batch_size: int = 1,
) -> ExportedProgram:
    """
    `torch.export.export` of the model's inference path (see [`ViTAStereoForExport`]).

    Args:
        model: the model, in the dtype and on the device the graph is to compute in.
        height, width: the traced size; multiples of `config.padding_multiple`.
        num_iterations: the back end's refinement iterations (default `config.eval_iterations`).
        static_shapes: fix the inputs to `(batch_size, 3, height, width)`; otherwise batch, height and width are
            dynamic, height and width multiples of `config.padding_multiple` from [`MIN_DYNAMIC_BLOCKS`] of them
            (declared in the program's range constraints; the program raises on other sizes).
        batch_size: the batch of a static graph.

    Returns:
        The `ExportedProgram`; `program.module()(left, right)` runs it.
    """
    check_export_options(model.config.padding_multiple, height, width, num_iterations, static_shapes)
    multiple = model.config.padding_multiple
    dynamic_shapes = None
    if not static_shapes:
        batch_size = DYNAMIC_EXAMPLE_BATCH_SIZE
        batch = Dim("batch")
        blocks = {axis: Dim(f"{axis}_blocks", min=MIN_DYNAMIC_BLOCKS) for axis in ("height", "width")}
        image = {0: batch, 2: multiple * blocks["height"], 3: multiple * blocks["width"]}
        dynamic_shapes = {name: image for name in INPUT_NAMES}
    module = ViTAStereoForExport(model.eval(), num_iterations)
    shapes = f"{batch_size}x3x{height}x{width}" + ("" if static_shapes else " (dynamic batch, height and width)")
    logger.info("torch.export: tracing %s, %d iterations, %s", shapes, module.num_iterations, model.dtype)
    with torch.no_grad(), without_fake_tensor_cache():
        return torch.export.export(
            module, example_inputs(model, batch_size, height, width), dynamic_shapes=dynamic_shapes, strict=False
        )


def without_fake_tensor_cache():
    """
    A context in which torch's tracers do not cache fake-tensor results. With dynamic shapes a cache hit rebuilds its
    output's symbolic sizes, which costs more than computing them: a dynamic trace runs faster without the cache.
    """
    return torch._dynamo.config.patch(fake_tensor_cache_enabled=False)


def export_torch_program(model: ViTAStereoModel, output: str | Path, **options) -> ExportedProgram:
    """
    [`export_program`], saved with `torch.export.save` under a temporary name and renamed ([`write_atomically`]):
    `torch.export.load(output)` reads it back.
    """
    program = export_program(model, **options)
    write_atomically(output, lambda path: torch.export.save(program, path))
    return program


def program_to_onnx(program: ExportedProgram, output: str | Path, opset_version: int | None = None) -> Path:
    """
    Translates an [`export_program`] to ONNX with `torch.onnx.export(..., dynamo=True)`, simplifies the graph with
    [`simplify_onnx`] and saves it to `output` (weights inside the file up to 2 GB, else in an external-data file
    beside it). The dynamic dimensions stay dynamic; inputs are named `pixel_values_left` and `pixel_values_right`,
    the output `predicted_disparity`.

    Args:
        opset_version: the ONNX opset (default: torch's recommended one).
    """
    missing = missing_packages(ONNX_PACKAGES)
    if missing:
        raise ImportError(f"ONNX export needs {', '.join(missing)}: pip install 'vitas-hf[export]'")
    logger.info("torch.onnx: translating the program to ONNX")
    with without_fake_tensor_cache():  # its decompositions trace the program again
        onnx_program = torch.onnx.export(
            program,
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            opset_version=opset_version,
            dynamo=True,
            optimize=False,
        )
    simplify_onnx(onnx_program.model)
    onnx_program.save(output)
    return Path(output)


def simplify_onnx(model: onnx_ir.Model) -> None:
    """
    Folds the constants of a translated ONNX graph (in place), removes what is then unused and merges repeated
    subexpressions: `torch.onnx.export`'s `optimize=True` without onnxscript's pattern rewriter, whose rewrites of a
    dynamic graph take many times longer than these passes (docs/deployment.md). ONNX Runtime fuses the operators
    itself when it loads the graph.
    """
    import onnx_ir as ir
    from onnx_ir.passes import common
    from onnxscript.optimizer import fold_constants

    ir.passes.Sequential(common.InlinePass(), common.RemoveUnusedFunctionsPass())(model)
    fold_constants(model)
    ir.passes.Sequential(
        common.RemoveUnusedNodesPass(),
        common.RemoveUnusedOpsetsPass(),
        common.LiftConstantsToInitializersPass(lift_all_constants=True, size_limit=0),
        common.DeduplicateInitializersPass(),
        common.CommonSubexpressionEliminationPass(),
        common.RemoveUnusedNodesPass(),
    )(model)


def export_onnx(model: ViTAStereoModel, output: str | Path, opset_version: int | None = None, **options) -> Path:
    """[`export_program`] with `**options`, then [`program_to_onnx`] to `output`."""
    return program_to_onnx(export_program(model, **options), output, opset_version)


def onnxruntime_session(path: str | Path, num_threads: int | None = None):
    """An `onnxruntime.InferenceSession` of an exported file on the CPU provider; `num_threads` intra-op threads."""
    try:
        import onnxruntime
    except ImportError as error:
        raise ImportError("running ONNX graphs needs onnxruntime: pip install 'vitas-hf[export]'") from error
    session_options = onnxruntime.SessionOptions()
    if num_threads is not None:
        session_options.intra_op_num_threads = num_threads
    return onnxruntime.InferenceSession(str(path), session_options, providers=["CPUExecutionProvider"])


def run_onnx(session, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Runs an exported ONNX graph on a pair; returns the `(batch_size, height, width)` disparity."""
    feeds = {name: view.detach().cpu().numpy() for name, view in zip(INPUT_NAMES, (left, right), strict=True)}
    return torch.from_numpy(session.run(list(OUTPUT_NAMES), feeds)[0])


def check_sizes(height: int, width: int, multiple: int, static_shapes: bool = False) -> list[tuple[int, int]]:
    """
    The sizes `--check` runs at: the traced `height` x `width`; for a dynamic graph also a smaller one (half of each
    side, at least the graph's minimum; left out when traced at the minimum) and a larger one of another aspect
    ratio (1.5 x the height, 2.5 x the width: 384 x 1280 for 256 x 512), all multiples of `multiple`.
    """
    if static_shapes:
        return [(height, width)]
    minimum = MIN_DYNAMIC_BLOCKS * multiple

    def size(length: float) -> int:
        return max(minimum, int(length) // multiple * multiple)

    smaller = (size(height / 2), size(width / 2))
    larger = (size(1.5 * height), size(2.5 * width))
    return [(height, width)] + ([smaller] if smaller != (height, width) else []) + [larger]


def check_export(
    run_export: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    model: ViTAStereoModel,
    sizes: list[tuple[int, int]],
    batch_size: int = 1,
    num_iterations: int | None = None,
    tolerance: float = 1e-3,
    noise_multiple: float = NOISE_MULTIPLE,
) -> list[tuple[tuple[int, int], ExportCheck]]:
    """
    An export, `run_export(left, right)`, against eager PyTorch on synthetic scenes of `batch_size` pairs at each
    of `sizes` (see [`check_sizes`]); `(height, width)` and the check per size.
    """
    checks = []
    for height, width in sizes:
        logger.info("checking against eager PyTorch at %dx3x%dx%d", batch_size, height, width)
        left, right = scene_inputs(model, batch_size, height, width)
        check = check_against_eager(run_export, model, left, right, num_iterations, tolerance, noise_multiple)
        checks.append(((height, width), check))
    return checks


__all__ = [
    "CHECK_PACKAGES",
    "FORMATS",
    "INPUT_NAMES",
    "MIN_DYNAMIC_BLOCKS",
    "NOISE_FLOOR_SCALE",
    "NOISE_MULTIPLE",
    "ONNX_PACKAGES",
    "OUTPUT_NAMES",
    "ExportCheck",
    "NonFiniteReferenceError",
    "ViTAStereoForExport",
    "check_against_eager",
    "check_export",
    "check_export_options",
    "check_sizes",
    "eager_noise_floor",
    "example_inputs",
    "export_onnx",
    "export_program",
    "export_torch_program",
    "missing_packages",
    "onnxruntime_session",
    "program_to_onnx",
    "run_onnx",
    "scene_inputs",
    "simplify_onnx",
    "without_fake_tensor_cache",
]
