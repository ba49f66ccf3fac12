"""Speed and memory of ViTAStereoModel per pair: time, peak memory and the time of each stage, against image size.

For every size and dtype: the wall time per pair (min and median of `--repeats` runs after `--warmup` runs), the peak
memory of the pass (CPU: the process's resident-set high-water mark, reset before each size and dtype through
/proc/self/clear_refs, and its rise over the resident set before the pass; CUDA: `torch.cuda.max_memory_allocated`),
the library's memory estimate for the same pass (`vitas_hf.memory`), and one more instrumented run split by stage:
backbone (DINOv2), adapter (SDM, PAFM, CAM), stems and context (IGEV CNN stems and context encoder), cost volume
(correlation volume, hourglass, initial disparity, lookup pyramids), iterations (lookups and GRU updates) and
upsampling. bfloat16 / float16 run under autocast with the disparities kept in float32; their max |difference| to the
float32 output of the same size is reported. `--dtypes auto` (the default) is the pipeline's choice for the device
(`vitas_hf.hardware.auto_dtype`: bfloat16 where it is native, float32 elsewhere), printed first. Convolution weights
are laid out per dtype as the pipeline lays them out (`ViTAStereoModel.to_fastest_layout`) unless `--layout` says
otherwise.
Sizes that are not multiples of 64 are padded bottom and right with 0, as the image processor pads. Cost per pixel
across sizes is summarised by the exponent of time ~ pixels^e.

    python benchmarks/benchmark_speed.py                                   # released sizes, 4 sizes, dtype auto
    python benchmarks/benchmark_speed.py --sizes 256x512 384x1280 --dtypes float32 --output speed.json --plot speed.png
    python benchmarks/benchmark_speed.py --config examples/configs/vitastereo_small.json --sizes 256x512 --repeats 3
    python benchmarks/benchmark_speed.py --device cuda --dtypes float32 bfloat16 float16 --compile reduce-overhead

Random-init weights time like trained ones; `--model` times a saved model. `--plot` needs matplotlib (not a
dependency of the library).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import time
from collections import defaultdict
from contextlib import ExitStack, contextmanager, nullcontext
from pathlib import Path
from unittest import mock

import torch
import torch.nn.functional as F
from torch import nn

from vitas_hf import ViTAStereoConfig, ViTAStereoModel, hardware, modeling_vitastereo
from vitas_hf.backends.igev import cost_volume
from vitas_hf.memory import estimate_inference_memory

RELEASED_SIZES = ((256, 512), (384, 1280), (736, 1280), (1024, 1536))
STAGES = ("backbone", "adapter", "stems and context", "cost volume", "iterations", "upsampling")


def parse_size(text: str) -> tuple[int, int]:
    height, width = text.lower().split("x")
    return int(height), int(width)


def build_model(args: argparse.Namespace) -> ViTAStereoModel:
    if args.model:
        return ViTAStereoModel.from_pretrained(args.model).eval()
    torch.manual_seed(0)
    config = ViTAStereoConfig.from_pretrained(args.config) if args.config else ViTAStereoConfig()
    return ViTAStereoModel(config).eval()


def random_pair(height: int, width: int, multiple: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """A (1, 3, H', W') pair, H' and W' padded up to `multiple` with 0 as the image processor pads."""
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(1, 3, height, width, generator=generator)
    right = torch.roll(left, shifts=-8, dims=-1)
    padding = (0, -width % multiple, 0, -height % multiple)
    return F.pad(left, padding).to(device), F.pad(right, padding).to(device)


def _read_status_mib(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def reset_peak_memory(device: torch.device) -> float:
    """Resets the peak-memory counter of `device`; returns the memory in use now (MiB)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        return torch.cuda.memory_allocated(device) / 2**20
    try:
        Path("/proc/self/clear_refs").write_text("5")  # Linux: resets VmHWM to the current resident set
    except OSError:
        pass
    return _read_status_mib("VmRSS") or 0.0


def peak_memory(device: torch.device) -> float:
    """The peak memory since the last reset (MiB): CUDA allocations, or the process's resident-set high-water mark."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    peak = _read_status_mib("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class StageTimer:
    """Accumulates wall time per stage of one forward pass through module hooks and wrapped calls."""

    def __init__(self, model: ViTAStereoModel, device: torch.device):
        self.model, self.device = model, device
        self.seconds: dict[str, float] = defaultdict(float)

    def _timed(self, stage: str, function):
        def wrapper(*args, **kwargs):
            synchronize(self.device)
            start = time.perf_counter()
            result = function(*args, **kwargs)
            synchronize(self.device)
            self.seconds[stage] += time.perf_counter() - start
            return result

        return wrapper

    @contextmanager
    def attached(self):
        backend = self.model.backend
        modules = {
            "adapter": [self.model.adapter],
            "backend": [backend],
            "stems and context": [backend.stem_2, backend.stem_4, backend.cnet, backend.context_zqr_convs],
            "iterations": [backend.update_block],
        }
        with ExitStack() as stack:
            for stage, stage_modules in modules.items():
                for module in stage_modules:
                    patched = mock.patch.object(module, "forward", self._timed(stage, module.forward))
                    stack.enter_context(patched)
            lookup = cost_volume.CombinedGeoEncodingVolume.__call__
            stack.enter_context(
                mock.patch.object(cost_volume.CombinedGeoEncodingVolume, "__call__", self._timed("iterations", lookup))
            )
            # the backbone runs through a function over transformers' module, not the module's forward
            backbone = modeling_vitastereo.hooked_feature_maps
            stack.enter_context(
                mock.patch.object(modeling_vitastereo, "hooked_feature_maps", self._timed("backbone", backbone))
            )
            upsample = backend.upsample_disparity
            stack.enter_context(mock.patch.object(backend, "upsample_disparity", self._timed("upsampling", upsample)))
            yield self

    def split(self) -> dict[str, float]:
        """Seconds per stage; the cost volume is what the back end spent outside its other stages."""
        seconds = dict(self.seconds)
        backend = seconds.pop("backend", 0.0)
        inner = sum(seconds.get(stage, 0.0) for stage in ("stems and context", "iterations", "upsampling"))
        seconds["cost volume"] = backend - inner
        return {stage: round(seconds.get(stage, 0.0), 4) for stage in STAGES}


def convolutions_channels_last(model: ViTAStereoModel) -> bool:
    """Whether the 3x3 convolution weights are laid out channels-last (1x1 kernels and 1-channel inputs are both)."""
    weight = next(m.weight for m in model.modules() if isinstance(m, nn.Conv2d) and m.kernel_size == (3, 3))
    return weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()


def autocast_for(device: torch.device, dtype: torch.dtype):
    return torch.autocast(device.type, dtype=dtype) if dtype != torch.float32 else nullcontext()


def measure(
    model: ViTAStereoModel,
    left: torch.Tensor,
    right: torch.Tensor,
    dtype: torch.dtype,
    iterations: int,
    repeats: int,
    warmup: int,
    split_stages: bool,
    upsample_all: bool = False,
) -> dict:
    """Times `model` on one pair; returns the numbers and the disparity."""
    device = left.device
    memory_before = reset_peak_memory(device)
    times = []
    with torch.inference_mode(), autocast_for(device, dtype):
        for step in range(warmup + repeats):
            synchronize(device)
            start = time.perf_counter()
            output = model(left, right, num_iterations=iterations, output_disparity_predictions=upsample_all)
            disparity = output.predicted_disparity
            synchronize(device)
            if step >= warmup:
                times.append(time.perf_counter() - start)
        peak = peak_memory(device)
        stages = None
        if split_stages:
            timer = StageTimer(model, device)
            with timer.attached():
                model(left, right, num_iterations=iterations, output_disparity_predictions=upsample_all)
            stages = timer.split()
    return {
        "seconds_min": round(min(times), 4),
        "seconds_median": round(statistics.median(times), 4),
        "seconds_all": [round(t, 4) for t in times],
        "memory_before_mib": round(memory_before, 1),
        "peak_memory_mib": round(peak, 1),
        "peak_rise_mib": round(peak - memory_before, 1),
        "stage_seconds": stages,
        "disparity": disparity.float().cpu(),
    }


def size_exponent(pixels: list[int], seconds: list[float]) -> float | None:
    """Least-squares slope of log(seconds) against log(pixels): 1 when the cost per pixel is constant."""
    if len(pixels) < 2:
        return None
    xs, ys = [math.log(p) for p in pixels], [math.log(s) for s in seconds]
    mean_x, mean_y = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mean_x) * (y - mean_y) for x, y in zip(xs, ys, strict=True)) / sum((x - mean_x) ** 2 for x in xs)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (time_axis, memory_axis) = plt.subplots(1, 2, figsize=(10, 4))
    for dtype in dict.fromkeys(result["dtype"] for result in results):
        rows = [result for result in results if result["dtype"] == dtype]
        pixels = [row["pixels"] / 1e6 for row in rows]
        time_axis.plot(pixels, [row["seconds_median"] for row in rows], "o-", label=dtype)
        memory_axis.plot(pixels, [row["peak_rise_mib"] / 1024 for row in rows], "o-", label=f"{dtype} measured")
        memory_axis.plot(pixels, [row["estimate_mib"] / 1024 for row in rows], "x--", label=f"{dtype} estimate")
    time_axis.set(xlabel="megapixels (padded)", ylabel="seconds per pair (median)", xscale="log", yscale="log")
    memory_axis.set(xlabel="megapixels (padded)", ylabel="peak memory rise (GiB)", xscale="log", yscale="log")
    for axis in (time_axis, memory_axis):
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="a saved model folder (default: random-init released sizes)")
    parser.add_argument("--config", help="a config.json for a random-init model of other sizes")
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=list(RELEASED_SIZES), metavar="HxW")
    parser.add_argument(
        "--dtypes",
        nargs="+",
        default=["auto"],
        choices=["auto", *hardware.DTYPE_NAMES],
        help="compute dtypes (auto: bfloat16 where the device computes it natively, else float32)",
    )
    parser.add_argument("--iterations", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    parser.add_argument(
        "--layout",
        choices=["fastest", "channels-last", "contiguous"],
        default="fastest",
        help="convolution weight layout (default: the pipeline's, `to_fastest_layout` per dtype)",
    )
    parser.add_argument(
        "--compile",
        nargs="?",
        const="default",
        choices=["default", "reduce-overhead", "max-autotune"],
        help="time the model with its repeated blocks compiled in this torch.compile mode (reduce-overhead: CUDA "
        "graphs); no stage split then",
    )
    parser.add_argument("--no-stages", action="store_true", help="skip the instrumented per-stage run")
    parser.add_argument(
        "--upsample-all",
        action="store_true",
        help="upsample every iteration, as the released code does at test time (default: the last only)",
    )
    parser.add_argument("--output", type=Path, help="write the results as JSON here")
    parser.add_argument("--plot", type=Path, help="plot time and memory against pixels here (needs matplotlib)")
    args = parser.parse_args()

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if "auto" in args.dtypes:
        print(hardware.describe_auto_dtype(device), flush=True)
    dtype_names = [str(hardware.resolve_dtype(name, device)).removeprefix("torch.") for name in args.dtypes]
    args.dtypes = list(dict.fromkeys(dtype_names))
    model = build_model(args).to(device)
    if args.compile:
        model.compile_repeated_blocks(mode=args.compile)
    multiple = model.config.padding_multiple

    results = []
    for height, width in args.sizes:
        left, right = random_pair(height, width, multiple, device)
        reference = None
        for dtype_name in args.dtypes:
            dtype = getattr(torch, dtype_name)
            hardware.warn_if_emulated(dtype, device)
            if args.layout == "fastest":
                model.to_fastest_layout(dtype)
            else:
                model.to_channels_last(args.layout == "channels-last")
            result = measure(
                model,
                left,
                right,
                dtype,
                args.iterations,
                args.repeats,
                args.warmup,
                split_stages=not (args.compile or args.no_stages),
                upsample_all=args.upsample_all,
            )
            disparity = result.pop("disparity")
            if dtype == torch.float32:
                reference = disparity
            padded = tuple(left.shape[-2:])
            result = {
                "size": [height, width],
                "padded_size": list(padded),
                "pixels": padded[0] * padded[1],
                "dtype": dtype_name,
                "channels_last": convolutions_channels_last(model),
                **result,
                "estimate_mib": round(estimate_inference_memory(model.config, padded, dtype) / 2**20, 1),
                "max_abs_diff_to_float32_px": (
                    round((disparity - reference).abs().max().item(), 4) if reference is not None else None
                ),
            }
            result["microseconds_per_pixel"] = round(result["seconds_median"] / result["pixels"] * 1e6, 3)
            results.append(result)
            stages = result["stage_seconds"] or {}
            print(
                f"{height}x{width} {dtype_name:>8}: min {result['seconds_min']:.3f} s, median "
                f"{result['seconds_median']:.3f} s, peak +{result['peak_rise_mib']:.0f} MiB (estimate "
                f"{result['estimate_mib']:.0f}), "
                + ", ".join(f"{stage} {seconds:.2f}" for stage, seconds in stages.items()),
                flush=True,
            )
    exponents = {}
    for dtype_name in args.dtypes:
        rows = [row for row in results if row["dtype"] == dtype_name]
        exponent = size_exponent([row["pixels"] for row in rows], [row["seconds_median"] for row in rows])
        exponents[dtype_name] = None if exponent is None else round(exponent, 3)
    report = {
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu ({torch.backends.cpu.get_cpu_capability()}), {torch.get_num_threads()} threads",
        "torch": torch.__version__,
        "parameters": sum(p.numel() for p in model.parameters()),
        "iterations": args.iterations,
        "layout": args.layout,
        "compile": args.compile,
        "upsample_every_iteration": args.upsample_all,
        "time_exponent_in_pixels": exponents,
        "results": results,
    }
    print(json.dumps({key: value for key, value in report.items() if key != "results"}))
    if args.output:
        args.output.write_text(json.dumps(report, indent=2))
    if args.plot:
        plot(results, args.plot)


if __name__ == "__main__":
    main()
