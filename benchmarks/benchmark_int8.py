#!/usr/bin/env python
"""
Static int8 (ONNX Runtime, calibrated) against float32 for the shipped model: seconds per pair, speed-up, mean
|disparity change| against float32 and EPE, on Motorcycle and on held-out synthetic scenes.

    python benchmarks/benchmark_int8.py                     # shipped model, Motorcycle size (512 x 768 padded), 16 it.
    python benchmarks/benchmark_int8.py --keep-float-modules ""   # every Conv and weight MatMul in int8
    python benchmarks/benchmark_int8.py --workdir int8_work       # keep the graphs; a second run reuses them

Steps: `vitas_hf.export.export_onnx` writes the float32 graph (static shapes, `--num-iterations` unrolled) at the
padded size of the Motorcycle pair; `vitas_hf.quantization.quantize_onnx_int8` (the recipe of `vitas-hf export
--quantize int8`: ONNX Runtime's static QDQ quantization of the `Conv` and `MatMul` nodes) calibrates it on
`--calibration-pairs` scenes of the library's synthetic *train* split rendered at the graph's size
(`vitas_hf.quantization.calibration_feeds`), never an evaluation pair or Motorcycle. The nodes of the modules matched by `--keep-float-modules` (regular expressions on the module path
torch.onnx records for each node; default `vitas_hf.quantization.KEEP_FLOAT_MODULES`) stay float32; see
docs/deployment.md for why each default is there. Then float32 ONNX Runtime, int8 ONNX Runtime, eager PyTorch float32
and, on a CPU with native bfloat16 (where `dtype="auto"` picks it), eager PyTorch under bfloat16 autocast run
alternately in one process (`--rounds` rounds after a warm-up, `--threads` intra-op threads each, the eager model laid
out by `to_fastest_layout` for its dtype), so that all see the same load; wall
and CPU seconds per pair are both printed (on a loaded machine the CPU seconds compare better).

Scores: mean |int8 - float32| (px, over the unpadded image) against the float32 graph; EPE against ground truth on
Motorcycle (valid pixels) and on `--eval-pairs` scenes of the synthetic *eval* split at the same size.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel, hardware
from vitas_hf.data.io import read_image, read_pfm
from vitas_hf.data.synthetic import SyntheticStereoScene, render_synthetic_record, synthetic_records
from vitas_hf.export import INPUT_NAMES, ViTAStereoForExport, export_onnx, onnxruntime_session
from vitas_hf.quantization import KEEP_FLOAT_MODULES, calibration_feeds, quantize_onnx_int8

ROOT = Path(__file__).resolve().parents[1]
MOTORCYCLE = ROOT / "examples" / "data" / "motorcycle"
SHIPPED_MODEL = ROOT / "models" / "vitastereo-small-synthetic"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=str(SHIPPED_MODEL), help="a saved ViTAStereo folder (default: shipped)")
    parser.add_argument("--num-iterations", type=int, default=16, help="GRU iterations unrolled in the graph")
    parser.add_argument("--calibration-pairs", type=int, default=6, help="synthetic train scenes to calibrate on")
    parser.add_argument("--eval-pairs", type=int, default=3, help="synthetic eval scenes to score")
    parser.add_argument(
        "--keep-float-modules",
        default=",".join(KEEP_FLOAT_MODULES),
        help="comma-separated regular expressions of module paths whose Conv/MatMul nodes stay float32",
    )
    parser.add_argument("--rounds", type=int, default=2, help="timed rounds after one warm-up round")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads of each runtime")
    parser.add_argument("--workdir", type=Path, default=Path("outputs/int8"), help="folder for the ONNX graphs")
    return parser.parse_args()


def graph_inputs(processor: ViTAStereoImageProcessor, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
    """The graph's two float32 inputs `(1, 3, H, W)` for a uint8 pair `(h, w, 3)`, padded as the model pads."""
    inputs = processor(left, right, return_tensors="np")
    return {name: np.asarray(inputs[name], dtype=np.float32) for name in INPUT_NAMES}


def end_point_error(disparity: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean |disparity - truth| over `valid` (default: where `truth` is finite and positive)."""
    valid = np.isfinite(truth) & (truth > 0) if valid is None else valid
    return float(np.abs(disparity[valid] - truth[valid]).mean())


def synthetic_scenes(split: str, count: int, height: int, width: int) -> list[SyntheticStereoScene]:
    """The first `count` scenes of the library's synthetic `split` ("train" or "eval")."""
    records = synthetic_records(None, split, count, height=height, width=width)
    return [render_synthetic_record(record["synthetic_scene"]) for record in records]


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    model = ViTAStereoModel.from_pretrained(args.model).eval()
    processor = ViTAStereoImageProcessor.from_pretrained(args.model)
    left, right = read_image(MOTORCYCLE / "im0.png"), read_image(MOTORCYCLE / "im1.png")
    truth = read_pfm(MOTORCYCLE / "disp0GT.pfm")
    height, width = truth.shape
    motorcycle = graph_inputs(processor, left, right)
    padded_height, padded_width = motorcycle[INPUT_NAMES[0]].shape[-2:]

    args.workdir.mkdir(parents=True, exist_ok=True)
    float_graph = args.workdir / f"float32_{padded_height}x{padded_width}_{args.num_iterations}it.onnx"
    if not float_graph.exists():
        export_onnx(
            model,
            float_graph,
            height=padded_height,
            width=padded_width,
            num_iterations=args.num_iterations,
            static_shapes=True,
        )
    keep_float = [pattern for pattern in args.keep_float_modules.split(",") if pattern]
    calibration = calibration_feeds(model, args.calibration_pairs, 1, padded_height, padded_width)
    int8_graph = args.workdir / "int8.onnx"
    num_quantized = quantize_onnx_int8(float_graph, int8_graph, calibration, keep_float)
    print(f"quantized {num_quantized} Conv/MatMul nodes; float32 kept for: {keep_float or 'none'}")

    sessions = {
        name: onnxruntime_session(path, args.threads)
        for name, path in (("onnx float32", float_graph), ("onnx int8", int8_graph))
    }
    eager = ViTAStereoForExport(model, args.num_iterations)
    eager_dtypes = {"eager float32": torch.float32}
    if hardware.auto_dtype("cpu")[0] == torch.bfloat16:  # elsewhere bfloat16 is slower than float32
        eager_dtypes["eager bfloat16"] = torch.bfloat16

    def run(name: str, feeds: dict[str, np.ndarray]) -> np.ndarray:
        if name in eager_dtypes:
            dtype = eager_dtypes[name]
            with torch.inference_mode(), torch.autocast("cpu", dtype, enabled=dtype != torch.float32):
                disparity = eager(*(torch.from_numpy(feeds[input_name]) for input_name in INPUT_NAMES))[0]
            return disparity.float().numpy()
        return sessions[name].run(None, feeds)[0][0]

    names = [*eager_dtypes, *sessions]
    seconds = {name: [] for name in names}
    cpu_seconds = {name: [] for name in names}
    outputs = {}
    for round_index in range(1 + args.rounds):
        for name in names:
            model.to_fastest_layout(eager_dtypes.get(name, torch.float32))  # as the pipeline lays it out, untimed
            start, cpu_start = time.perf_counter(), time.process_time()
            outputs[name] = run(name, motorcycle)[:height, :width]
            if round_index:
                seconds[name].append(time.perf_counter() - start)
                cpu_seconds[name].append(time.process_time() - cpu_start)
    eval_scenes = synthetic_scenes("eval", args.eval_pairs, height, width)
    eval_feeds = [graph_inputs(processor, scene.left, scene.right) for scene in eval_scenes]
    reference = outputs["onnx float32"]
    print(
        f"\n{args.model}, Motorcycle {height}x{width} (padded {padded_height}x{padded_width}), "
        f"{args.num_iterations} iterations, {args.threads} thread(s), {args.rounds} alternating rounds"
    )
    print(
        "| | s / pair | CPU s / pair | speed-up over eager float32 | over ONNX float32 | mean abs change vs float32 (px) "
        "| Motorcycle EPE (px) | synthetic eval EPE (px) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        model.to_fastest_layout(eager_dtypes.get(name, torch.float32))
        mean = float(np.mean(seconds[name]))
        synthetic = np.mean(
            [
                end_point_error(run(name, feeds)[:height, :width], scene.disparity, scene.valid)
                for feeds, scene in zip(eval_feeds, eval_scenes, strict=True)
            ]
        )
        print(
            f"| {name} | {mean:.2f} | {np.mean(cpu_seconds[name]):.2f} | {np.mean(seconds['eager float32']) / mean:.2f}x "
            f"| {np.mean(seconds['onnx float32']) / mean:.2f}x | {np.abs(outputs[name] - reference).mean():.3f} "
            f"| {end_point_error(outputs[name], truth):.3f} | {synthetic:.3f} |"
        )


if __name__ == "__main__":
    main()
