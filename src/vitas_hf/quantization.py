"""
Static int8 for CPU inference: an exported float32 ONNX graph ([`~vitas_hf.export.export_onnx`]) quantized by ONNX
Runtime, calibrated on the library's own synthetic scenes.

ONNX Runtime's `quant_pre_process` and `quantize_static` put quantize / dequantize pairs (QDQ) around the graph's
`Conv` and `MatMul` nodes: weights int8 per output channel, activations uint8 per tensor, each range the mean over
[`calibration_feeds`] (scenes of the synthetic *train* split at the graph's size, never an evaluation pair) of each
scene's min and max (ONNX Runtime's `CalibMovingAverage`): the union of the scenes' ranges spends the 256 steps on
extremes that one scene reaches, and moved the disparity more (docs/deployment.md, "int8"). The
nodes of the modules in [`KEEP_FLOAT_MODULES`] stay float32: each moves the disparity by far more than the rest
when quantized alone (docs/deployment.md, "int8"); so do the products of two activations ([`nodes_to_quantize`]). [`check_quantized`] scores a quantized graph by its mean |change|
from eager float32 PyTorch, [`MAX_MEAN_CHANGE`] at most: int8 rounding is not an export's rounding, so the noise-floor
check of [`~vitas_hf.export.check_export`] does not apply.

Needs `pip install vitas-hf[export]` (onnx, onnxscript, onnxruntime). The command is `vitas-hf export --format onnx
--quantize int8` ([`~vitas_hf.commands.export`]).
"""

from __future__ import annotations

import ast
import contextlib
import logging
import re
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .data.io import write_atomically
from .export import INPUT_NAMES, ViTAStereoForExport, scene_inputs
from .image_processing_vitastereo import ViTAStereoImageProcessor
from .modeling_vitastereo import ViTAStereoModel

logger = logging.getLogger(__name__)

QUANTIZATIONS = ("int8",)
QUANTIZED_OPS = ("Conv", "MatMul")
KEEP_FLOAT_MODULES = (
    r"update_block\.encoder\.convd1$",  # reads the 1/4-resolution disparity: uint8 steps of ~0.5 full-size px
    r"update_block\.encoder\.convc[12]$",  # read the geometry and correlation lookup at every iteration
    r"update_block\.disp_head\.conv2$",  # writes the update added at every iteration: the rounding accumulates
    r"backend\.classifier$",  # the cost logits of the initial disparity's soft-argmin (disparity regression)
    r"backend\.spx",  # the convex-upsampling logits (softmax weights)
    r"backend\.(stem_2|stem_4|conv|desc)(\.|$)",  # image stems and the features the correlation is built from
    r"backend\.(corr_stem|corr_feature_att|cost_agg)(\.|$)",  # the correlation volume's 3D aggregation
)
"""Regular expressions on the module path torch.onnx records for each node: these modules' `Conv` / `MatMul` nodes
stay float32 (IGEV's names; other back ends' modules are all quantized)."""
DEFAULT_CALIBRATION_PAIRS = 6
MAX_MEAN_CHANGE = 0.3
"""`--check`'s bound for a quantized graph: mean |int8 - eager float32| in pixels, over the whole image."""


def module_paths(graph_path: str | Path) -> dict[str, str]:
    """Each node's innermost module path (torch.onnx's `pkg.torch.onnx.name_scopes` metadata), by node name."""
    import onnx

    paths = {}
    for node in onnx.load(str(graph_path), load_external_data=False).graph.node:
        metadata = {prop.key: prop.value for prop in node.metadata_props}
        scopes = ast.literal_eval(metadata.get("pkg.torch.onnx.name_scopes", "[]"))
        paths[node.name] = scopes[-2] if len(scopes) > 1 else ""
    return paths


def calibration_feeds(
    model: ViTAStereoModel, num_feeds: int, batch_size: int, height: int, width: int
) -> list[dict[str, np.ndarray]]:
    """
    `num_feeds` graph inputs, each `batch_size` scenes of the synthetic train split rendered at `height` x `width`
    and prepared as [`ViTAStereoImageProcessor`] prepares a real pair: `{input name: (batch_size, 3, height, width)
    float32}`.
    """
    from .data.synthetic import render_synthetic_record, synthetic_records  # only here: it imports `datasets`

    records = synthetic_records(None, "train", num_feeds * batch_size, height=height, width=width)
    processor = ViTAStereoImageProcessor(do_resize=False, pad_multiple=model.config.padding_multiple)
    feeds = []
    for start in range(0, len(records), batch_size):
        scenes = [render_synthetic_record(record["synthetic_scene"]) for record in records[start : start + batch_size]]
        inputs = processor([scene.left for scene in scenes], [scene.right for scene in scenes], return_tensors="np")
        feeds.append({name: np.asarray(inputs[name], dtype=np.float32) for name in INPUT_NAMES})
    return feeds


def nodes_to_quantize(graph, paths: dict[str, str], keep_float: Sequence[str] = KEEP_FLOAT_MODULES) -> list[str]:
    """
    The names of the `Conv` and `MatMul` nodes of an ONNX `graph` to quantize: all but those of the modules matching
    `keep_float` (by `paths`, [`module_paths`]) and the `MatMul`s of two activations (attention scores and their
    weighted sums, the all-pairs correlation), whose second input is computed rather than a weight: both sides would
    be quantized per tensor, and the softmax ONNX Runtime fuses after a quantized product is slower than float32's
    (measured: docs/deployment.md, "int8").
    """
    constants = {tensor.name for tensor in graph.initializer}
    constants |= {output for node in graph.node if node.op_type == "Constant" for output in node.output}
    patterns = [re.compile(pattern) for pattern in keep_float]
    return [
        node.name
        for node in graph.node
        if node.op_type in QUANTIZED_OPS
        and not any(pattern.search(paths.get(node.name, "")) for pattern in patterns)
        and not (node.op_type == "MatMul" and node.input[1] not in constants)
    ]


def quantize_onnx_int8(
    float_graph: str | Path,
    output: str | Path,
    feeds: Sequence[dict[str, np.ndarray]],
    keep_float: Sequence[str] = KEEP_FLOAT_MODULES,
) -> int:
    """
    Writes the static int8 graph of `float_graph` to `output` (atomically), calibrated on `feeds` (see
    [`calibration_feeds`]), the nodes of [`nodes_to_quantize`] in int8 (the modules matching `keep_float` and the
    products of two activations float32). Returns how many nodes were quantized.
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.calibrate import CalibrationDataReader
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.feeds = iter(feeds)

        def get_next(self):
            return next(self.feeds, None)

    paths = module_paths(float_graph)  # quant_pre_process keeps the node names, not their metadata
    with tempfile.TemporaryDirectory(prefix="vitas-int8-") as work:
        prepared = Path(work) / "prepared.onnx"
        quant_pre_process(str(float_graph), str(prepared), skip_symbolic_shape=True)
        nodes = nodes_to_quantize(onnx.load(str(prepared), load_external_data=False).graph, paths, keep_float)
        logger.info("calibrating %d Conv/MatMul nodes on %d synthetic feed(s)", len(nodes), len(feeds))
        with quiet_root_logger():  # ONNX Runtime's quantizer logs a line per copied bias on the root logger
            write_atomically(
                output,
                lambda path: quantize_static(
                    str(prepared),
                    str(path),
                    Reader(),
                    quant_format=QuantFormat.QDQ,
                    op_types_to_quantize=list(QUANTIZED_OPS),
                    nodes_to_quantize=nodes,
                    per_channel=True,
                    activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                    extra_options={"CalibMovingAverage": True},  # each range: the mean of the feeds' min and max
                ),
            )
    return len(nodes)


@contextlib.contextmanager
def quiet_root_logger(level: int = logging.WARNING) -> Iterator[None]:
    """While active, the root logger drops records below `level`."""
    root = logging.getLogger()
    previous = root.level
    root.setLevel(max(previous, level))
    try:
        yield
    finally:
        root.setLevel(previous)


@dataclass(frozen=True)
class QuantizedCheck:
    """
    A quantized graph against eager float32 PyTorch on one batch, in pixels.

    Attributes:
        mean_change: mean |quantized - eager| over every pixel.
        max_change: max |quantized - eager|.
        bound: the largest accepted `mean_change`.
    """

    mean_change: float
    max_change: float
    bound: float = MAX_MEAN_CHANGE

    @property
    def passed(self) -> bool:
        return self.mean_change <= self.bound


def check_quantized(
    run_export: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    model: ViTAStereoModel,
    sizes: list[tuple[int, int]],
    batch_size: int = 1,
    num_iterations: int | None = None,
    bound: float = MAX_MEAN_CHANGE,
) -> list[tuple[tuple[int, int], QuantizedCheck]]:
    """
    A quantized graph, `run_export(left, right)`, against eager float32 PyTorch on synthetic scenes of `batch_size`
    pairs (the export check's, [`~vitas_hf.export.scene_inputs`]) at each of `sizes`; `(height, width)` and the check
    per size.
    """
    module = ViTAStereoForExport(model.eval(), num_iterations)
    checks = []
    for height, width in sizes:
        logger.info("checking against eager float32 PyTorch at %dx3x%dx%d", batch_size, height, width)
        left, right = scene_inputs(model, batch_size, height, width)
        with torch.no_grad():
            change = (run_export(left, right).float() - module(left, right).float()).abs()
        checks.append(((height, width), QuantizedCheck(change.mean().item(), change.max().item(), bound)))
    return checks


__all__ = [
    "DEFAULT_CALIBRATION_PAIRS",
    "KEEP_FLOAT_MODULES",
    "MAX_MEAN_CHANGE",
    "QUANTIZATIONS",
    "QUANTIZED_OPS",
    "QuantizedCheck",
    "calibration_feeds",
    "check_quantized",
    "module_paths",
    "nodes_to_quantize",
    "quantize_onnx_int8",
]
