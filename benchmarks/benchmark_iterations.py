#!/usr/bin/env python
r"""
Adaptive compute against the fixed iteration count: what `num_iterations="auto"` and the video warm start cost and
save, on held-out synthetic scenes with exact ground truth from the library's own generator (never an evaluation pair).

    python benchmarks/benchmark_iterations.py --model models/vitastereo-small-synthetic \
        --scenes-per-kind 4 --height 224 --width 512 --max-disparity 112 --output outputs/iterations

Five parts, each printed as a Markdown table and written to `--output` (`results.json`, `results.md`, `tradeoff.png`):

1. **Fixed counts and auto**: on the `kinds` evaluation split (`synthetic_records(scene_mix="kinds")`, the scenes
   `benchmarks/evaluate_synthetic_kinds.py` scores), the model through the `stereo-matching` pipeline, batch 1,
   `--dtype` (float32 unless said), with each of `--counts` and `auto` at each of `--tolerances` (`max_iterations` the model's
   `eval_iterations`, its fixed default, unless `--max-iterations`): EPE,
   bad-2 (in %), mean iterations, seconds per pair (the minimum of `--repeats` timed passes after a warm-up; the
   settings take turns scene by scene, so that all see the same load), and
   the plot `tradeoff.png`: seconds per pair against EPE.
2. **Stop statistics**: which per-pair statistic of an update tracks the error left best. For every
   scene the per-iteration EPE (auto's `max_iterations` as a fixed count, every step) and each candidate statistic of every step's
   update (mean |delta|, its 90th and 99th percentiles, the share of pixels moving more than 0.5 px); stopping at
   the first step whose statistic is at most a threshold is then replayed for a sweep of thresholds, and for each
   statistic the table gives the EPE excess over the full count at the thresholds that spend about 25% and 50% of
   the iterations. The statistic with the smaller excess at the same spend wins.
3. **Video**: two rendered sequences of `--frames` frames: `static` (one scene, fresh sensor noise and exposure on
   every frame, so any change of the prediction is flicker) and `moving` (a camera panning across a wider scene, a
   textured object sliding in front). Per sequence, at the default tolerance, cold `auto`, warm `auto`
   ([`vitas_hf.VideoWarmStart`]) without its guard and with its default one, and the fixed default: EPE, iterations
   and seconds per frame, and flicker, the mean |d_t - d_(t-1)| over the pixels whose ground truth did not change.
4. **The guard**: each sequence's guard-free warm frames' `first_update` against the first frame after a cut (the
   moving sequence after the static one), the numbers the guard's threshold `vitas_hf.warm_start.DEFAULT_SCENE_CUT`
   was chosen from.
5. **Coarse to fine** (`--parts coarse`, not run by default: minutes per pass): `--large-scenes` held-out scenes at
   `--large-size`, the fixed default and `auto` from a cold start against both started from a pass at
   `--coarse-scale` (the pipeline's `coarse_to_fine`; its seconds include the coarse pass, its iterations are the
   full-size pass's).

Iteration counts and errors do not depend on the machine; the seconds do: run it on an otherwise quiet machine and
give its processor with the numbers (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from vitas_hf import StereoMatchingPipeline, VideoWarmStart, ViTAStereoModel, hardware
from vitas_hf.backends import base
from vitas_hf.data.synthetic import (
    SCENE_KINDS,
    SyntheticSceneConfig,
    SyntheticStereoGenerator,
    render_synthetic_record,
    synthetic_records,
)
from vitas_hf.modeling_vitastereo import DEFAULT_TOLERANCE
from vitas_hf.warm_start import DEFAULT_SCENE_CUT

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODEL = ROOT / "models" / "vitastereo-small-synthetic"
BAD_THRESHOLD = 2.0
VIDEO_SEED = 9_000_001  # far from the generator's training and evaluation seeds
MOVING_SHIFT = 3  # pixels the camera pans per frame
MOVER_SIZE = 48  # the moving object's side in pixels, at most half the frame's height
STATISTICS = {
    "mean": lambda moved: moved.mean(dim=1),
    "p90": lambda moved: torch.quantile(moved, 0.9, dim=1),
    "p99": lambda moved: torch.quantile(moved, 0.99, dim=1),
    "share>0.5": lambda moved: (moved > 0.5).float().mean(dim=1) * 100,
}
"""Candidate stop statistics of an update (B, pixels) of |delta| in full-resolution pixels."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=str(SHIPPED_MODEL), help="a saved ViTAStereo folder (default: shipped)")
    parser.add_argument("--scenes-per-kind", type=int, default=4)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--counts", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    parser.add_argument("--tolerances", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    parser.add_argument(
        "--max-iterations",
        type=int,
        help="auto's most steps (default: the model's eval_iterations, its fixed default)",
    )
    parser.add_argument(
        "--parts",
        nargs="+",
        choices=("synthetic", "statistics", "video", "coarse"),
        default=["synthetic", "statistics", "video"],
        help="which parts to run (statistics: the stop statistics compared; video: parts 3 and 4; coarse: part 5)",
    )
    parser.add_argument(
        "--large-size", type=int, nargs=2, default=[1024, 1536], metavar=("H", "W"), help="part 5's scene size"
    )
    parser.add_argument("--large-scenes", type=int, default=2, help="part 5's held-out scenes")
    parser.add_argument("--large-max-disparity", type=float, default=160.0, help="part 5's largest disparity")
    parser.add_argument("--coarse-scale", type=float, default=0.5, help="part 5's coarse pass scale")
    parser.add_argument("--frames", type=int, default=12, help="frames per video sequence (0: no video part)")
    parser.add_argument("--repeats", type=int, default=1, help="timed passes per pair (the minimum counts)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--dtype",
        choices=("float32", "bfloat16", "auto"),
        default="float32",
        help="the pipeline's dtype (default float32, whose iterations and errors do not depend on the machine; auto: "
        "what the pipeline runs by default, bfloat16 autocast on a CPU that computes it natively)",
    )
    parser.add_argument("--output", type=Path, help="write results.json, results.md and tradeoff.png here")
    args = parser.parse_args(argv)
    if args.scenes_per_kind < 1 or args.frames < 0 or args.repeats < 1 or min(args.counts) < 1:
        parser.error("--scenes-per-kind, --repeats and every count must be at least 1, --frames at least 0")
    if min(args.tolerances) < 0:
        parser.error("--tolerances must be non-negative")
    return args


def scores(prediction: torch.Tensor, target: np.ndarray) -> tuple[float, float]:
    """EPE and bad-2 (in %) over the pixels with ground truth."""
    target = torch.from_numpy(target)
    error = (prediction - target).abs()[target > 0]
    return error.mean().item(), 100 * (error > BAD_THRESHOLD).float().mean().item()


def timed(call, repeats: int):
    """`call()`'s result and the least seconds of `repeats` runs."""
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - start)
    return result, best


def held_out_scenes(count: int, height: int, width: int, max_disparity: float) -> list:
    """The first `count` scenes of the `kinds` mix's evaluation split at `height` x `width`, rendered."""
    records = synthetic_records(None, "eval", count, height, width, max_disparity, scene_mix="kinds")
    return [render_synthetic_record(record["synthetic_scene"]) for record in records]


def fixed_and_auto(stereo: StereoMatchingPipeline, scenes, args) -> list[dict]:
    """Part 1: one row per setting."""
    settings = [(f"fixed {count}", {"num_iterations": count}) for count in args.counts]
    settings += [
        (
            f"auto {tolerance:g} px",
            {"num_iterations": "auto", "max_iterations": args.max_iterations, "tolerance": tolerance},
        )
        for tolerance in args.tolerances
    ]
    return scored_settings(stereo, scenes, settings, args.repeats)


def coarse_to_fine(stereo: StereoMatchingPipeline, args) -> list[dict]:
    """Part 5: at `--large-size`, the fixed default and `auto` from a cold start against both warm-started from a
    pass at `--coarse-scale` (the pipeline's `coarse_to_fine`, whose seconds include the coarse pass)."""
    height, width = args.large_size
    scenes = held_out_scenes(args.large_scenes, height, width, args.large_max_disparity)
    auto = {"num_iterations": "auto", "max_iterations": args.max_iterations}
    scale = {"coarse_to_fine": args.coarse_scale}
    settings = [
        ("fixed default", {}),
        (f"auto {DEFAULT_TOLERANCE:g} px", auto),
        (f"coarse {args.coarse_scale:g}, then fixed default", scale),
        (f"coarse {args.coarse_scale:g}, then auto {DEFAULT_TOLERANCE:g} px", scale | auto),
    ]
    print(f"{len(scenes)} held-out scenes, {height}x{width} (coarse to fine)", flush=True)
    return scored_settings(stereo, scenes, settings, args.repeats)


def scored_settings(stereo: StereoMatchingPipeline, scenes, settings: list[tuple[str, dict]], repeats: int) -> list:
    """One row per (name, pipeline options) setting: the scenes' mean EPE, bad-2, iterations and seconds. The settings
    take turns on each scene, in an order that flips from scene to scene, so that all of them see the same load (a
    host whose speed drifts during the run moves every row alike)."""
    stereo(scenes[0].left, scenes[0].right)  # warm-up
    default = stereo.model.config.eval_iterations
    measured = {name: [] for name, _ in settings}
    progress = tqdm(total=len(settings) * len(scenes), desc="scenes x settings", unit="pair")
    for index, scene in enumerate(scenes):
        for name, options in settings if index % 2 == 0 else settings[::-1]:
            result, elapsed = timed(
                lambda scene=scene, options=options: stereo((scene.left, scene.right), **options), repeats
            )
            iterations = result.get("iterations_used", options.get("num_iterations", default))
            measured[name].append((*scores(result["predicted_disparity"], scene.disparity), iterations, elapsed))
            progress.update()
    rows = []
    for name, _ in settings:
        epe, bad, iterations, seconds = (float(np.mean(column)) for column in zip(*measured[name], strict=True))
        rows.append({"setting": name, "epe": epe, "bad_2": bad, "iterations": iterations, "seconds": seconds})
        progress.write(f"  {name}: EPE {epe:.3f}, {iterations:.1f} iterations, {seconds:.3f} s per pair")
    progress.close()
    return rows


@torch.no_grad()
def stop_statistics(model: ViTAStereoModel, stereo: StereoMatchingPipeline, scenes, max_iterations: int) -> dict:
    """Part 2: per statistic, the EPE excess of replayed stops at about 25% and 50% of the iterations."""
    per_scene = []  # (EPE per step (T,), {statistic: (T,)})
    recorded: list[torch.Tensor] = []
    original = base.update_size

    def recording(delta: torch.Tensor) -> torch.Tensor:
        recorded.append(delta.detach().float().abs().amax(dim=1).flatten(1))
        return original(delta)

    for scene in scenes:
        inputs = stereo.image_processor(scene.left, scene.right, return_tensors="pt")
        height, width = scene.disparity.shape
        outputs = model(**inputs, num_iterations=max_iterations, output_disparity_predictions=True)
        epe = [scores(step[0, :height, :width], scene.disparity)[0] for step in outputs.disparity_predictions]
        recorded.clear()
        base.update_size = recording
        try:
            model(**inputs, num_iterations="auto", max_iterations=max_iterations, tolerance=0.0)
        finally:
            base.update_size = original
        factor = inputs["pixel_values_left"].shape[-1] / _working_width(recorded[0], inputs)
        moved = torch.cat(recorded) * factor  # (T, pixels) in full-resolution pixels
        per_scene.append((np.array(epe), {name: statistic(moved).numpy() for name, statistic in STATISTICS.items()}))

    table = {}
    for name in STATISTICS:
        values = np.concatenate([statistics[name] for _, statistics in per_scene])
        thresholds = np.unique(np.quantile(values, np.linspace(0, 1, 200)))
        replays = []
        for threshold in thresholds:
            steps, excess = [], []
            for epe, statistics in per_scene:
                below = np.nonzero(statistics[name] <= threshold)[0]
                stop = below[0] if len(below) else len(epe) - 1
                steps.append(stop + 1)
                excess.append(epe[stop] - epe[-1])
            replays.append((float(np.mean(steps)), float(np.mean(excess)), float(np.max(excess)), float(threshold)))
        table[name] = {}
        for share in (0.25, 0.5):
            budget = share * max_iterations
            within = [replay for replay in replays if replay[0] <= budget] or [min(replays)]
            best = min(within, key=lambda replay: replay[1])
            table[name][f"{share:.0%}"] = dict(
                zip(("iterations", "mean_excess", "max_excess", "threshold"), best, strict=True)
            )
    return table


def _working_width(moved: torch.Tensor, inputs) -> float:
    """The width of the back end's working scale, from one recorded update of `pixels` values (the aspect ratio is
    that of the padded input)."""
    height, width = inputs["pixel_values_left"].shape[-2:]
    return (moved.shape[1] * width / height) ** 0.5


def render_sequences(args) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Part 3's sequences: per name, the frames' (left, right, ground truth)."""
    config = SyntheticSceneConfig(
        height=args.height, width=args.width + MOVING_SHIFT * args.frames, max_disparity=args.max_disparity
    )
    generator = SyntheticStereoGenerator(config)
    rng = np.random.default_rng(VIDEO_SEED)

    still = generator.render(VIDEO_SEED, photometric=False)
    static = []
    for _ in range(args.frames):
        gain = rng.uniform(0.9, 1.1)
        views = [
            np.clip(view[:, : args.width] * gain + rng.normal(0, 2.0, view[:, : args.width].shape), 0, 255)
            for view in (still.left, still.right)
        ]
        static.append((*(view.astype(np.uint8) for view in views), still.disparity[:, : args.width]))

    wide = generator.render(VIDEO_SEED + 1, photometric=False)
    mover_size = min(MOVER_SIZE, args.height // 2)
    mover = rng.integers(0, 256, (mover_size, mover_size, 3), dtype=np.uint8)
    mover_disparity = 0.8 * args.max_disparity
    moving = []
    for frame in range(args.frames):
        start = MOVING_SHIFT * frame
        left, right = wide.left[:, start : start + args.width].copy(), wide.right[:, start : start + args.width].copy()
        disparity = wide.disparity[:, start : start + args.width].copy()
        top = args.height // 3
        x = int(mover_disparity) + 4 * frame  # slides right, 4 px per frame, always inside both views
        left[top : top + mover_size, x : x + mover_size] = mover
        right_x = x - int(mover_disparity)
        right[top : top + mover_size, right_x : right_x + mover_size] = mover
        disparity[top : top + mover_size, x : x + mover_size] = int(mover_disparity)
        moving.append((left, right, disparity))
    return {"static": static, "moving": moving}


def video(stereo: StereoMatchingPipeline, sequences, max_iterations: int, tolerance: float) -> tuple[dict, dict]:
    """Parts 3 and 4: per sequence and mode the per-frame means and the flicker; the warm frames' first updates and
    the cut's."""
    auto = {"num_iterations": "auto", "max_iterations": max_iterations, "tolerance": tolerance}
    # the guard-free warm start shows what the warm start itself does (and gives the first updates the guard's
    # default was chosen from); the guarded one is what `VideoWarmStart()` gives a user
    modes = {
        "fixed default": None,
        "cold auto": None,
        "warm auto, no guard": VideoWarmStart(scene_cut=None),
        "warm auto": VideoWarmStart(),
    }
    table, first_updates = {}, {**{f"{name} warm frames": [] for name in sequences}, "cut": []}

    def predict_frame(mode: str, warm_start: VideoWarmStart | None, left: np.ndarray, right: np.ndarray) -> dict:
        if mode == "fixed default":
            return stereo((left, right))
        if warm_start is None:
            return stereo((left, right), **auto)
        return warm_start(stereo, left, right, **auto)

    for name, frames in sequences.items():
        for mode, warm_start in modes.items():
            rows, previous = [], None
            for left, right, target in frames:
                result, seconds = timed(
                    lambda left=left, right=right, mode=mode, warm_start=warm_start: predict_frame(
                        mode, warm_start, left, right
                    ),
                    1,
                )
                prediction = result["predicted_disparity"]
                epe, _ = scores(prediction, target)
                flicker = None
                if previous is not None:
                    unchanged = torch.from_numpy(previous[1] == target)
                    flicker = (prediction - previous[0]).abs()[unchanged].mean().item()
                if mode == "warm auto, no guard" and result["warm_start"]:
                    first_updates[f"{name} warm frames"].append(result["first_update"])
                rows.append(
                    (epe, result.get("iterations_used", stereo.model.config.eval_iterations), seconds, flicker)
                )
                previous = (prediction, target)
            flickers = [row[3] for row in rows if row[3] is not None]
            table[f"{name}/{mode}"] = {
                "epe": float(np.mean([row[0] for row in rows])),
                "iterations": float(np.mean([row[1] for row in rows])),
                "seconds": float(np.mean([row[2] for row in rows])),
                "flicker": float(np.mean(flickers)) if flickers else float("nan"),
            }
            print(f"  {name}/{mode}: {table[f'{name}/{mode}']}", flush=True)
        if name == "static":
            # the cut: the moving sequence's first frame, warm-started from the static sequence's last
            left, right, _ = sequences["moving"][0]
            cut = modes["warm auto, no guard"](stereo, left, right, **auto)
            first_updates["cut"].append(cut["first_update"])
        for warm_start in modes.values():
            if warm_start is not None:
                warm_start.reset()
    return table, first_updates


def plot(rows: list[dict], path: Path) -> None:
    """Seconds per pair (x) against EPE (y), one labelled point per setting, with OpenCV."""
    size, margin = (720, 480), 60
    image = np.full((size[1], size[0], 3), 255, np.uint8)
    seconds, epe = np.array([row["seconds"] for row in rows]), np.array([row["epe"] for row in rows])

    def place(x: float, y: float) -> tuple[int, int]:
        span_x, span_y = max(np.ptp(seconds), 1e-9), max(np.ptp(epe), 1e-9)
        px = margin + (x - seconds.min()) / span_x * (size[0] - 2 * margin)
        py = size[1] - margin - (y - epe.min()) / span_y * (size[1] - 2 * margin)
        return int(px), int(py)

    cv2.line(image, (margin, size[1] - margin), (size[0] - margin, size[1] - margin), (0, 0, 0), 1)
    cv2.line(image, (margin, margin), (margin, size[1] - margin), (0, 0, 0), 1)
    cv2.putText(image, f"s/pair {seconds.min():.2f}-{seconds.max():.2f}", (margin, size[1] - 20), 0, 0.5, (0, 0, 0))
    cv2.putText(image, f"EPE {epe.min():.3f}-{epe.max():.3f} px", (5, margin - 20), 0, 0.5, (0, 0, 0))
    taken = []  # the placed labels' boxes (x0, y0, x1, y1)
    for row in rows:
        point = place(row["seconds"], row["epe"])
        colour = (200, 60, 0) if row["setting"].startswith("auto") else (0, 0, 200)
        cv2.circle(image, point, 5, colour, -1)
        origin = _label_origin(point, cv2.getTextSize(row["setting"], 0, 0.4, 1)[0], taken, size)
        cv2.putText(image, row["setting"], origin, 0, 0.4, colour)
    cv2.imwrite(str(path), image)


def _label_origin(
    point: tuple[int, int], text: tuple[int, int], taken: list, size: tuple[int, int]
) -> tuple[int, int]:
    """Where a label of `text` (width, height) pixels goes beside `point`: the first of a few places around it whose box
    overlaps no box in `taken` and stays inside the image of `size` (the up-right one if none is free); its box is
    added to `taken`."""
    width, height = text
    places = [
        (6, -6),
        (6, height + 6),
        (-width - 6, -6),
        (-width - 6, height + 6),
        (6, -height - 12),
        (6, 2 * height + 12),
    ]
    for dx, dy in [*places, places[0]]:
        x, y = point[0] + dx, point[1] + dy
        box = (x, y - height, x + width, y + 2)
        inside = box[0] >= 0 and box[1] >= 0 and box[2] < size[0] and box[3] < size[1]
        if inside and not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in taken):
            break
    taken.append(box)
    return x, y


def markdown(results: dict) -> str:
    lines = []
    for part in ("synthetic", "coarse_to_fine"):
        if part not in results:
            continue
        lines += ["", "| setting | EPE (px) | bad-2 (%) | mean iterations | s / pair |", "|---|---|---|---|---|"]
        for row in results[part]:
            lines.append(
                f"| {row['setting']} | {row['epe']:.3f} | {row['bad_2']:.2f} | {row['iterations']:.2f} | "
                f"{row['seconds']:.3f} |"
            )
    if "statistics" in results:
        lines += ["", "| statistic | spend | mean iterations | mean EPE excess | max EPE excess | threshold |"]
        lines.append("|---|---|---|---|---|---|")
        for name, spends in results["statistics"].items():
            for spend, row in spends.items():
                lines.append(
                    f"| {name} | {spend} | {row['iterations']:.2f} | {row['mean_excess']:+.4f} | "
                    f"{row['max_excess']:+.4f} | {row['threshold']:.4g} |"
                )
    if "video" in results:
        lines += [
            "",
            "| sequence / mode | EPE (px) | iterations / frame | s / frame | flicker (px) |",
            "|---|---|---|---|---|",
        ]
        for name, row in results["video"].items():
            lines.append(
                f"| {name} | {row['epe']:.3f} | {row['iterations']:.2f} | {row['seconds']:.3f} | {row['flicker']:.4f} |"
            )
        updates = results["first_updates"]
        summaries = [
            f"{key.split()[0]} median {np.median(values):.3f} px, max {np.max(values):.3f} px"
            for key, values in updates.items()
            if key != "cut" and values
        ]
        lines += [
            "",
            f"first_update of the warm frames without a guard: {'; '.join(summaries)}; after the scene cut: "
            f"{', '.join(f'{value:.3f}' for value in updates['cut'])} px (the guard's default: "
            f"{DEFAULT_SCENE_CUT:g} px)",
        ]
    return "\n".join(lines).strip()


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    model = ViTAStereoModel.from_pretrained(args.model).eval().to(args.device)
    stereo = StereoMatchingPipeline(model=model, device=args.device, dtype=args.dtype)
    print(hardware.describe_auto_dtype(stereo.device) if args.dtype == "auto" else f"dtype: {args.dtype}", flush=True)
    args.max_iterations = args.max_iterations or model.config.eval_iterations
    results = {}
    if {"synthetic", "statistics"} & set(args.parts):  # the parts that read the split
        count = args.scenes_per_kind * len(SCENE_KINDS)
        scenes = held_out_scenes(count, args.height, args.width, args.max_disparity)
        print(f"{len(scenes)} held-out scenes, {args.height}x{args.width}", flush=True)
    if "synthetic" in args.parts:
        results["synthetic"] = fixed_and_auto(stereo, scenes, args)
    if "statistics" in args.parts:
        with torch.no_grad():
            results["statistics"] = stop_statistics(model, stereo, scenes, args.max_iterations)
    if "video" in args.parts and args.frames:
        results["video"], results["first_updates"] = video(
            stereo, render_sequences(args), args.max_iterations, DEFAULT_TOLERANCE
        )
    if "coarse" in args.parts:
        results["coarse_to_fine"] = coarse_to_fine(stereo, args)
    table = markdown(results)
    print(table)
    if args.output:
        args.output.mkdir(parents=True, exist_ok=True)
        (args.output / "results.json").write_text(json.dumps(results, indent=2))
        (args.output / "results.md").write_text(table + "\n")
        if "synthetic" in results:
            plot(results["synthetic"], args.output / "tradeoff.png")


if __name__ == "__main__":
    main()
