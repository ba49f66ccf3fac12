"""Inference speed and memory of ViTAStereoModel.

Times the forward pass (mean over repeats, after warm-up) and reports peak memory, in float32 and in bfloat16
autocast, for the inference path (only the last GRU iteration upsampled) and for the path that upsamples every
iteration, as the released code does at test time.

    python benchmarks/benchmark_inference.py --height 384 --width 1248 --iterations 32          # released sizes
    python benchmarks/benchmark_inference.py --model path/to/converted --device cuda --repeats 10
    python benchmarks/benchmark_inference.py --tiny --height 256 --width 512                     # quick check

Random-init weights give the same timings as trained ones; pass `--model` to time a converted checkpoint.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from contextlib import nullcontext

import torch

from vitas_hf import ViTAStereoConfig, ViTAStereoModel


def build_model(args: argparse.Namespace) -> ViTAStereoModel:
    if args.model:
        return ViTAStereoModel.from_pretrained(args.model)
    if args.tiny:
        config = ViTAStereoConfig(
            backbone_config=dict(
                model_type="dinov2",
                hidden_size=384,
                num_hidden_layers=12,
                num_attention_heads=6,
                out_indices=[3, 6, 9, 12],
                apply_layernorm=True,
                reshape_hidden_states=True,
            )
        )
        return ViTAStereoModel(config)
    return ViTAStereoModel(ViTAStereoConfig())


def peak_memory_mib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # whole-process high-water mark on Linux


def time_forward(model, left, right, iterations, dtype, upsample_all, repeats, warmup) -> dict:
    device = left.device
    autocast = torch.autocast(device.type, dtype=dtype) if dtype != torch.float32 else nullcontext()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    with torch.inference_mode(), autocast:
        for step in range(warmup + repeats):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            start = time.perf_counter()
            model(left, right, num_iterations=iterations, output_disparity_predictions=upsample_all)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if step >= warmup:
                times.append(time.perf_counter() - start)
    return {
        "dtype": str(dtype).removeprefix("torch."),
        "upsample_every_iteration": upsample_all,
        "seconds_mean": sum(times) / len(times),
        "seconds_min": min(times),
        "peak_memory_mib": round(peak_memory_mib(device), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="a converted model folder (default: random-init released sizes)")
    parser.add_argument("--tiny", action="store_true", help="a ViT-S/14 backbone instead of ViT-L/14")
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--width", type=int, default=1248)
    parser.add_argument("--iterations", type=int, default=32)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--output", help="also write the results as JSON here")
    args = parser.parse_args()

    device = torch.device(args.device)
    torch.manual_seed(0)
    model = build_model(args).eval().to(device)
    left = torch.randn(1, 3, args.height, args.width, device=device)
    right = torch.roll(left, shifts=-8, dims=-1)
    results = []
    for dtype_name in args.dtypes:
        for upsample_all in (False, True):
            result = time_forward(
                model,
                left,
                right,
                args.iterations,
                getattr(torch, dtype_name),
                upsample_all,
                args.repeats,
                args.warmup,
            )
            results.append(result)
            print(
                f"{result['dtype']:>9} upsample_all={upsample_all!s:5} {result['seconds_mean'] * 1000:9.1f} ms "
                f"(min {result['seconds_min'] * 1000:.1f})  peak {result['peak_memory_mib']:.0f} MiB"
            )
    report = {
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu ({torch.get_num_threads()} threads)",
        "input": [args.height, args.width],
        "iterations": args.iterations,
        "parameters": sum(p.numel() for p in model.parameters()),
        "results": results,
    }
    if args.output:
        with open(args.output, "w") as f:
            json.dump(report, f, indent=2)
    print(json.dumps({k: v for k, v in report.items() if k != "results"}))


if __name__ == "__main__":
    main()
