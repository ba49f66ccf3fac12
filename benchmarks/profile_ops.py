"""Where a forward pass spends its time, per operator: `torch.profiler`'s self CPU time and call count of the top
operators, for each dtype (float32, bfloat16 autocast) and weight layout (contiguous, channels-last), for the library
as it is ("new") and for its previous inference path ("previous": BatchNorms applied after their convolutions, DINOv2's
GELU into a new tensor, the GRU's concatenations in `torch.cat`'s own layout and dtype, PyTorch's fused attention on
every CPU), side by side in one process so that both see the same load.

Each profiled pass runs in its own `torch.autocast` region after one warm-up pass, as the pipeline runs it (autocast
casts the float32 weights again in every region). The released ViT-L sizes (`ViTAStereoConfig()`, random init)
unless `--model` or `--config` says otherwise. Prints one table per (path, dtype, layout) and a side-by-side table of
the operators the paths differ in; `--output` writes every number as JSON.

    python benchmarks/profile_ops.py --size 256x512 --iterations 4 --threads 2 --output profile_ops.json
    python benchmarks/profile_ops.py --model models/vitastereo-small-synthetic --dtypes bfloat16 --layouts fastest
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import time
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile

from vitas_hf import ViTAStereoConfig, ViTAStereoModel, backbone, hardware
from vitas_hf.backends.igev import blocks, context, update

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
PATHS = ("previous", "new")
WATCHED = (
    "aten::copy_",
    "aten::gelu",
    "aten::gelu_",
    "aten::native_batch_norm",
    "aten::mkldnn_convolution",
    "aten::_scaled_dot_product_flash_attention_for_cpu",
    "aten::bmm",
)


def processor_name() -> str:
    """The CPU's model name from /proc/cpuinfo, with PyTorch's vector capability."""
    name = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    return f"{name}{_cpu_family()} ({torch.backends.cpu.get_cpu_capability()})"


def _cpu_family() -> str:
    """ ", CPU family F model M" from /proc/cpuinfo (which AMD leaves out of the model name), or ""."""
    fields = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("cpu family", "model") and key.strip() not in fields:
                fields[key.strip()] = value.strip()
    return f", CPU family {fields['cpu family']} model {fields['model']}" if len(fields) == 2 else ""


def _norm_after_convolution(conv: torch.nn.Module, norm: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    return norm(conv(x))


def _plain_concatenation(tensors: tuple[torch.Tensor, ...], weight: torch.Tensor) -> torch.Tensor:
    return torch.cat(tensors, dim=1)


@contextlib.contextmanager
def previous_inference_path() -> Iterator[None]:
    """The inference path before BatchNorm folding, the in-place GELU, the GRU's concatenations in the
    convolution's layout and dtype and the blocked bfloat16 attention: BatchNorms after their convolutions, DINOv2's
    GELU into a new tensor, `torch.cat`'s own layout and dtype, and PyTorch's fused attention on every CPU."""
    with (
        mock.patch.object(hardware, "blocked_attention_is_faster", lambda device, dtype: False),
        mock.patch.object(update, "concatenate_for_convolution", _plain_concatenation),
        mock.patch.object(blocks, "convolve_and_normalize", _norm_after_convolution),
        mock.patch.object(context, "convolve_and_normalize", _norm_after_convolution),
        mock.patch.object(backbone.InPlaceGELU, "forward", lambda self, hidden_state: F.gelu(hidden_state)),
    ):
        yield


def lay_out(model: ViTAStereoModel, layout: str, dtype: torch.dtype) -> str:
    """Lays out `model`'s convolution weights (`"fastest"`: as `to_fastest_layout` does for `dtype`, the rule of
    both paths); returns the layout."""
    if layout == "fastest":
        layout = "channels-last" if hardware.prefers_channels_last("cpu", dtype) else "contiguous"
    model.to_channels_last(layout == "channels-last")
    return layout


def inference_path(path: str) -> contextlib.AbstractContextManager:
    return previous_inference_path() if path == "previous" else contextlib.nullcontext()


def run_pass(model: ViTAStereoModel, pair: tuple[torch.Tensor, torch.Tensor], dtype: torch.dtype, iterations: int):
    """One forward pass in its own autocast region (none for float32), as the pipeline runs it."""
    with torch.inference_mode(), torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
        return model(*pair, num_iterations=iterations).predicted_disparity


def profile_pass(model, pair, dtype, iterations, top) -> dict:
    """Wall time and the top operators by self CPU time of one pass after one warm-up pass."""
    run_pass(model, pair, dtype, iterations)
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        run_pass(model, pair, dtype, iterations)
    seconds = time.perf_counter() - start
    events = sorted(profiler.key_averages(), key=lambda event: -event.self_cpu_time_total)
    total_ms = sum(event.self_cpu_time_total for event in events) / 1e3
    ops = [
        {"name": event.key, "self_ms": round(event.self_cpu_time_total / 1e3, 1), "calls": event.count}
        for event in events
    ]
    watched = {op["name"]: op for op in ops if op["name"] in WATCHED}
    return {"seconds": round(seconds, 3), "self_cpu_ms": round(total_ms, 1), "top": ops[:top], "watched": watched}


def print_table(title: str, result: dict) -> None:
    print(f"\n{title}: {result['seconds']:.2f} s profiled, self CPU {result['self_cpu_ms']:.0f} ms")
    print(f"  {'operator':52s} {'self ms':>9s} {'calls':>6s} {'%':>6s}")
    for op in result["top"]:
        share = 100 * op["self_ms"] / result["self_cpu_ms"]
        print(f"  {op['name'][:52]:52s} {op['self_ms']:9.1f} {op['calls']:6d} {share:6.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="a saved model (default: random init of --config)")
    parser.add_argument("--config", help="a config.json (default: the released sizes, ViTAStereoConfig())")
    parser.add_argument("--size", default="256x512", help="HxW, multiples of 32")
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--dtypes", nargs="+", choices=sorted(DTYPES), default=["float32", "bfloat16"])
    parser.add_argument(
        "--layouts", nargs="+", choices=["contiguous", "channels-last", "fastest"], default=["contiguous", "fastest"]
    )
    parser.add_argument("--paths", nargs="+", choices=PATHS, default=list(PATHS))
    parser.add_argument("--top", type=int, default=15)
    parser.add_argument("--threads", type=int, help="torch.set_num_threads")
    parser.add_argument("--output", type=Path, help="write the results as JSON")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    height, width = (int(side) for side in args.size.lower().split("x"))
    torch.manual_seed(0)
    if args.model:
        model = ViTAStereoModel.from_pretrained(args.model).eval()
    else:
        config = ViTAStereoConfig.from_pretrained(args.config) if args.config else ViTAStereoConfig()
        model = ViTAStereoModel(config).eval()
    left = torch.randn(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    pair = (left, torch.roll(left, shifts=-8, dims=-1))

    results = []
    print(
        f"processor: {processor_name()}, {torch.get_num_threads()} threads, {args.size}, {args.iterations} iterations"
    )
    for dtype_name in args.dtypes:
        for layout_choice in args.layouts:
            for path in args.paths:  # the paths alternate within each dtype and layout
                layout = lay_out(model, layout_choice, DTYPES[dtype_name])
                with inference_path(path):
                    result = profile_pass(model, pair, DTYPES[dtype_name], args.iterations, args.top)
                result.update(path=path, dtype=dtype_name, layout=layout, layout_choice=layout_choice)
                results.append(result)
                print_table(f"{path}, {dtype_name}, {layout} ({layout_choice})", result)

    print("\nside by side (self ms / calls):")
    print(f"  {'dtype, layout choice, path':46s} {'seconds':>8s} " + " ".join(f"{op[6:][:20]:>20s}" for op in WATCHED))
    for result in results:
        cells = []
        for op in WATCHED:
            entry = result["watched"].get(op)
            cells.append(f"{entry['self_ms']:.0f} / {entry['calls']}" if entry else "-")
        label = f"{result['dtype']}, {result['layout_choice']} ({result['layout']}), {result['path']}"
        print(f"  {label:46s} {result['seconds']:8.2f} " + " ".join(f"{cell:>20s}" for cell in cells))
    if args.output:
        summary = {
            "processor": processor_name(),
            "threads": torch.get_num_threads(),
            "size": args.size,
            "iterations": args.iterations,
            "model": args.model or args.config or "ViTAStereoConfig()",
            "results": results,
        }
        args.output.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
