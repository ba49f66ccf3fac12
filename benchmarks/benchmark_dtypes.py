r"""The dtype table: seconds per pair in float32 and bfloat16 autocast, the speed-up over float32, for the library's
inference path ("new") against its previous one ("previous": BatchNorms after their convolutions, DINOv2's GELU into
a new tensor, the GRU's concatenations in `torch.cat`'s layout and dtype, PyTorch's fused attention on every CPU;
`profile_ops.previous_inference_path`),
each in the layouts asked for, alternating pass by pass in one process so that every variant sees the same load.

Variants are `path:layout`, the layout `fastest` (`to_fastest_layout`'s rule for the dtype), `contiguous` or
`channels-last`. Models are `released` (the released ViT-L sizes, `ViTAStereoConfig()`, random init) or a saved
model's folder. Per model, size, dtype and variant: min and median seconds over `--repeats` rounds after `--warmup`
rounds, the speed-up over the same variant's float32 and over the previous path's same dtype, and the max |difference|
of the disparity to the previous path's float32 output (0 to rounding for new float32: the same sums). The CPU time
of each pass (`time.process_time`, all threads) is given too: on a loaded machine it moves far less than the wall
time.

    python benchmarks/benchmark_dtypes.py --models released models/vitastereo-small-synthetic \
        --sizes 256x512 384x1280 --iterations 32 --repeats 3 --threads 2 --output dtypes.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from profile_ops import DTYPES, inference_path, lay_out, processor_name, run_pass

from vitas_hf import ViTAStereoConfig, ViTAStereoModel, hardware

DEFAULT_VARIANTS = ("previous:fastest", "new:fastest", "new:channels-last")


def load_model(name: str) -> ViTAStereoModel:
    if name == "released":
        torch.manual_seed(0)
        return ViTAStereoModel(ViTAStereoConfig()).eval()
    return ViTAStereoModel.from_pretrained(name).eval()


def random_pair(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    left = torch.randn(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    return left, torch.roll(left, shifts=-8, dims=-1)


def time_variants(model, pair, dtypes, variants, iterations, repeats, warmup) -> list[dict]:
    """Every (dtype, variant) timed once per round, rounds alternating; the disparity of the last round kept."""
    seconds = {(dtype, variant): [] for dtype in dtypes for variant in variants}
    cpu_seconds = {key: [] for key in seconds}
    disparities, layouts = {}, {}
    for round_index in range(warmup + repeats):
        for dtype in dtypes:
            for variant in variants:
                path, layout = variant.split(":")
                layouts[dtype, variant] = lay_out(model, layout, DTYPES[dtype])
                with inference_path(path):
                    start, cpu_start = time.perf_counter(), time.process_time()
                    disparities[dtype, variant] = run_pass(model, pair, DTYPES[dtype], iterations).float()
                    elapsed, cpu_elapsed = time.perf_counter() - start, time.process_time() - cpu_start
                if round_index >= warmup:
                    seconds[dtype, variant].append(elapsed)
                    cpu_seconds[dtype, variant].append(cpu_elapsed)
    reference = disparities.get(("float32", "previous:fastest"))
    rows = []
    for (dtype, variant), times in seconds.items():
        float32 = seconds.get(("float32", variant))
        previous = seconds.get((dtype, "previous:fastest"))
        difference = None if reference is None else (disparities[dtype, variant] - reference).abs().max().item()
        rows.append(
            {
                "dtype": dtype,
                "variant": variant,
                "layout": layouts[dtype, variant],
                "seconds_min": round(min(times), 3),
                "seconds_median": round(statistics.median(times), 3),
                "seconds_all": [round(t, 3) for t in times],
                "cpu_seconds_min": round(min(cpu_seconds[dtype, variant]), 3),
                "speedup_over_float32": round(min(float32) / min(times), 3) if float32 else None,
                "speedup_over_previous": round(min(previous) / min(times), 3) if previous else None,
                "max_abs_difference_to_previous_float32": difference,
            }
        )
    return rows


def print_rows(model_name: str, size: str, rows: list[dict]) -> None:
    print(
        f"\n| {model_name}, {size} | layout | min / median s | CPU s (min) | over float32 | over previous | "
        "max abs diff px |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for row in rows:
        speedups = [row["speedup_over_float32"], row["speedup_over_previous"]]
        cells = [f"{value:.2f}x" if value else "-" for value in speedups]
        difference = row["max_abs_difference_to_previous_float32"]
        print(
            f"| {row['dtype']}, {row['variant']} | {row['layout']} | {row['seconds_min']:.2f} / "
            f"{row['seconds_median']:.2f} | {row['cpu_seconds_min']:.2f} | {cells[0]} | {cells[1]} | "
            f"{'-' if difference is None else f'{difference:.2g}'} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=["released", "models/vitastereo-small-synthetic"])
    parser.add_argument("--sizes", nargs="+", default=["256x512", "384x1280"], help="HxW, multiples of 32")
    parser.add_argument("--dtypes", nargs="+", choices=sorted(DTYPES), default=["float32", "bfloat16"])
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), help="path:layout")
    parser.add_argument("--iterations", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, help="torch.set_num_threads")
    parser.add_argument("--output", type=Path, help="write the results as JSON")
    args = parser.parse_args()
    for variant in args.variants:
        path, _, layout = variant.partition(":")
        if path not in ("previous", "new") or layout not in ("fastest", "contiguous", "channels-last"):
            parser.error(
                f"--variants takes path:layout, path previous or new, layout fastest, contiguous or "
                f"channels-last; got {variant!r}"
            )
    if args.threads:
        torch.set_num_threads(args.threads)
    header = (
        f"processor: {processor_name()}, {torch.get_num_threads()} threads, {args.iterations} iterations, "
        f"{args.repeats} alternating rounds after {args.warmup}; {hardware.describe_auto_dtype('cpu')}"
    )
    print(header)
    results = []
    for model_name in args.models:
        model = load_model(model_name)
        for size in args.sizes:
            height, width = (int(side) for side in size.lower().split("x"))
            rows = time_variants(
                model,
                random_pair(height, width),
                args.dtypes,
                args.variants,
                args.iterations,
                args.repeats,
                args.warmup,
            )
            print_rows(model_name, size, rows)
            results.append({"model": model_name, "size": size, "rows": rows})
            if args.output:  # written after each size, so that an interrupted run keeps what it measured
                args.output.write_text(json.dumps({"header": header, "results": results}, indent=2))


if __name__ == "__main__":
    main()
