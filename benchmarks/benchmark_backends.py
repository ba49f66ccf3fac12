"""Size and cost of the three back ends at the released ViT-L/14 sizes.

For each back end: parameters (whole model and back end alone) and forward GFLOPs (matrix products, convolutions
and attention, as `torch.utils.flop_counter` counts them; elementwise work is left out) at the given input size and
the back end's default eval iterations, counted on the meta device (no compute, no memory). With `--time`, also the
mean wall-clock time of the float32 forward pass (random weights) and, on CUDA, its peak memory.

    python benchmarks/benchmark_backends.py --height 256 --width 512                 # parameters and GFLOPs
    python benchmarks/benchmark_backends.py --height 256 --width 512 --time --repeats 2
    python benchmarks/benchmark_backends.py --config models/vitastereo-small-synthetic  # the sizes of a config
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from vitas_hf import ViTAStereoConfig, ViTAStereoModel
from vitas_hf.configuration_vitastereo import BACKENDS


def forward_gflops(config: ViTAStereoConfig, height: int, width: int) -> float:
    with torch.device("meta"):
        model = ViTAStereoModel(config).eval()
        left, right = torch.zeros(1, 3, height, width), torch.zeros(1, 3, height, width)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(left, right)
    return counter.get_total_flops() / 1e9


def time_forward(config: ViTAStereoConfig, height: int, width: int, device: str, repeats: int) -> dict:
    model = ViTAStereoModel(config).eval().to(device)
    left, right = torch.randn(1, 3, height, width, device=device), torch.randn(1, 3, height, width, device=device)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    with torch.inference_mode():
        for step in range(repeats + 1):  # the first call warms up
            start = time.perf_counter()
            model(left, right)
            if device.startswith("cuda"):
                torch.cuda.synchronize(device)
            if step:
                times.append(time.perf_counter() - start)
    result = {"seconds": sum(times) / len(times)}
    if device.startswith("cuda"):
        result["peak_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return result


def benchmark_row(config: ViTAStereoConfig, height: int, width: int, time_device: str | None, repeats: int) -> dict:
    """One back end's row: its config's eval iterations, parameters and GFLOPs; timings on `time_device` if given."""
    with torch.device("meta"):
        model = ViTAStereoModel(config)
    row = {
        "backend": config.backend,
        "eval_iterations": config.eval_iterations,
        "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "backend_parameters_m": sum(p.numel() for p in model.backend.parameters()) / 1e6,
        "gflops": forward_gflops(config, height, width),
    }
    if time_device is not None:
        row.update(time_forward(config, height, width, time_device, repeats))
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument(
        "--config",
        help="a config folder or config.json whose sizes to count instead of the released ones (its back end is "
        "replaced by each of --backends)",
    )
    parser.add_argument("--time", action="store_true", help="also time the forward pass (random weights)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    base = ViTAStereoConfig.from_pretrained(args.config).to_dict() if args.config else {}
    for backend in args.backends:
        config = ViTAStereoConfig(**{**base, "backend": backend})
        row = benchmark_row(config, args.height, args.width, args.device if args.time else None, args.repeats)
        print(json.dumps(row))


if __name__ == "__main__":
    main()
