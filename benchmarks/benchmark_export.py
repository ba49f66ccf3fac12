"""ONNX Runtime against eager PyTorch: time per pair and the largest disparity difference.

Exports the model once to ONNX (dynamic batch, height and width), then for each size times eager PyTorch
(`torch.inference_mode`, float32) and ONNX Runtime's CPU provider on the same pair (a synthetic scene, as
`vitas-hf export --check` uses), alternating the two in one process, and reports the mean seconds per pair, the
ratio ONNX Runtime / eager and max |ONNX - eager| in pixels, next to the noise floor: how far eager PyTorch itself
moves when the left view is scaled by 1 + 1e-6 (random weights make the GRU iterations amplify float32 rounding; a
trained model far less).

    python benchmarks/benchmark_export.py                                    # released sizes, 256x512 and 384x1280
    python benchmarks/benchmark_export.py --model path/to/converted --repeats 5
    python benchmarks/benchmark_export.py --config examples/configs/vitastereo_small.json --iterations 16
    python benchmarks/benchmark_export.py --onnx vitastereo.onnx        # keep the export; a second run reuses it
    python benchmarks/benchmark_export.py --disparity-head-scale 0.1     # random weights, meaningful differences

Random-init weights give the same timings as trained ones. Both runtimes get `--threads` intra-op threads.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import torch

from vitas_hf import ViTAStereoConfig, ViTAStereoModel
from vitas_hf.export import (
    ViTAStereoForExport,
    eager_noise_floor,
    export_onnx,
    onnxruntime_session,
    run_onnx,
    scene_inputs,
)


def build_model(args: argparse.Namespace) -> ViTAStereoModel:
    if args.model:
        model = ViTAStereoModel.from_pretrained(args.model)
    else:
        torch.manual_seed(0)
        model = ViTAStereoModel(ViTAStereoConfig.from_pretrained(args.config) if args.config else ViTAStereoConfig())
    with torch.no_grad():
        for parameter in model.backend.update_block.disp_head.conv2.parameters():
            parameter.mul_(args.disparity_head_scale)
    return model.eval()


def parse_size(text: str) -> tuple[int, int]:
    height, width = text.lower().split("x")
    return int(height), int(width)


@torch.inference_mode()
def run_eager(module: ViTAStereoForExport, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    return module(left, right)


def time_alternately(runs: dict[str, Callable[[], torch.Tensor]], repeats: int, warmup: int):
    """Mean wall time of each run over `repeats` rounds (one call of each per round, after `warmup` rounds), and
    each run's last output."""
    times = {name: [] for name in runs}
    outputs = {}
    for round_index in range(warmup + repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            outputs[name] = run()
            if round_index >= warmup:
                times[name].append(time.perf_counter() - start)
    return {name: sum(values) / len(values) for name, values in times.items()}, outputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="a saved model folder (default: random-init released sizes)")
    parser.add_argument("--config", help="a config.json for a random-init model of other sizes")
    parser.add_argument(
        "--onnx", type=Path, help="ONNX file of this model: timed if it exists, else exported there and kept"
    )
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=[(256, 512), (384, 1280)], metavar="HxW")
    parser.add_argument("--iterations", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument(
        "--disparity-head-scale",
        type=float,
        default=1.0,
        help="scale the GRU's disparity head (0.1: random weights update about 1 px per iteration, as trained ones "
        "do, instead of tens of pixels, which makes the differences meaningful; timings are unchanged)",
    )
    parser.add_argument("--output", help="also write the results as JSON here")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    model = build_model(args)
    module = ViTAStereoForExport(model, args.iterations)
    with tempfile.TemporaryDirectory() as folder:
        onnx_path = args.onnx or Path(folder) / "vitastereo.onnx"
        export_seconds = None
        if not onnx_path.exists():
            start = time.perf_counter()
            export_onnx(
                model,
                onnx_path,
                height=args.sizes[0][0],
                width=args.sizes[0][1],
                num_iterations=args.iterations,
            )
            export_seconds = time.perf_counter() - start
            print(f"exported {onnx_path} in {export_seconds:.1f} s")
        session = onnxruntime_session(onnx_path, num_threads=args.threads)
        results = []
        for height, width in args.sizes:
            left, right = scene_inputs(model, 1, height, width)
            runs = {
                "eager": partial(run_eager, module, left, right),
                "onnxruntime": partial(run_onnx, session, left, right),
            }
            times, outputs = time_alternately(runs, args.repeats, args.warmup)
            eager_s, onnx_s = times["eager"], times["onnxruntime"]
            result = {
                "input": [height, width],
                "eager_seconds": eager_s,
                "onnxruntime_seconds": onnx_s,
                "onnxruntime_over_eager": onnx_s / eager_s,
                "max_abs_difference_px": (outputs["onnxruntime"] - outputs["eager"]).abs().max().item(),
                "eager_noise_floor_px": eager_noise_floor(module, left, right, outputs["eager"]),
            }
            results.append(result)
            print(
                f"{height}x{width}: eager {eager_s:.2f} s, onnxruntime {onnx_s:.2f} s "
                f"(ratio {result['onnxruntime_over_eager']:.2f}), max |diff| {result['max_abs_difference_px']:.2e} px "
                f"(eager noise floor {result['eager_noise_floor_px']:.2e} px)"
            )
    report = {
        "device": f"cpu ({args.threads} threads of {os.cpu_count()})",
        "load_average_1min": [load_before, os.getloadavg()[0]],  # before and after: other work on the machine
        "iterations": args.iterations,
        "parameters": sum(p.numel() for p in model.parameters()),
        "export_seconds": export_seconds,
        "repeats": args.repeats,
        "disparity_head_scale": args.disparity_head_scale,
        "results": results,
    }
    if args.output:
        Path(args.output).write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
