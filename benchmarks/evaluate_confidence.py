#!/usr/bin/env python
r"""
How well the model's confidence (`result["confidence"]`) ranks its own errors, on the held-out synthetic split
(`synthetic_records(scene_mix="kinds")`'s evaluation scenes: exact ground truth, never a training seed): the
sparsification curves (EPE and bad-2 of the pixels kept at each density, the least confident removed first) and
their areas (AUC), beside the oracle's (pixels removed by their true error) and random removal's (the all-pixel
value at every density, its expectation); and the left-right check's mask (`lr_check`, a second pass) scored at its
own density, beside the confidence's best pixels at that density. `--motorcycle` scores Motorcycle (full size)
the same way (never tuned on), and `--timing-repeats N` times the model's pass on it with and without the
confidence, alternating N times in this process (so both see the same load).

    python benchmarks/evaluate_confidence.py --model models/vitastereo-small-synthetic \
        --scenes-per-kind 4 --height 224 --width 512 --max-disparity 112 --threads 2 \
        --motorcycle --timing-repeats 5 --plot outputs/confidence_sparsification.png --output outputs/confidence.json

Pixels of every scene are pooled (each with ground truth). Float32, the model's evaluation iterations.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from transformers import pipeline

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel  # importing vitas_hf registers the pipeline
from vitas_hf.confidence import sparsification_auc, sparsification_curve
from vitas_hf.data.io import read_image, read_pfm
from vitas_hf.data.synthetic import SCENE_KINDS, render_synthetic_record, synthetic_records

MOTORCYCLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "motorcycle"
RANKINGS = ("confidence", "oracle", "random")
COLOURS = {"confidence": (200, 90, 20), "oracle": (40, 160, 40), "random": (60, 60, 200)}  # BGR
BAD_THRESHOLD = 2.0


def random_curve(error: torch.Tensor, densities: list[float]) -> dict[str, list[float]]:
    """Random removal's expected curve: the all-pixel EPE and bad-2 at every density."""
    epe, bad = error.double().mean().item(), 100 * (error > BAD_THRESHOLD).double().mean().item()
    return {"density": list(densities), "epe": [epe] * len(densities), "bad": [bad] * len(densities)}


def plot_curves(curves: dict[str, dict[str, list[float]]], path: str, size: tuple[int, int] = (420, 640)) -> None:
    """bad-2 against density for each ranking, drawn with OpenCV (no plotting library needed)."""
    height, width = size
    margin = 50
    canvas = np.full((height, width, 3), 255, np.uint8)
    top = max(max(curve["bad"]) for curve in curves.values()) * 1.05 or 1.0

    def point(density: float, value: float) -> tuple[int, int]:
        x = margin + density * (width - 2 * margin)
        y = height - margin - value / top * (height - 2 * margin)
        return round(x), round(y)

    cv2.rectangle(canvas, point(0, 0), point(1, top), (0, 0, 0), 1)
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        x, y = point(tick, 0)
        cv2.putText(canvas, f"{tick:g}", (x - 10, y + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(canvas, f"{top:.1f}", (5, margin), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(canvas, "density", (width // 2 - 25, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(canvas, "bad-2 (%) of kept pixels", (margin, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    for row, (name, curve) in enumerate(curves.items()):
        points = np.array([point(d, v) for d, v in zip(curve["density"], curve["bad"], strict=True)], np.int32)
        cv2.polylines(canvas, [points], False, COLOURS[name], 2, cv2.LINE_AA)
        legend = (margin + 10, margin + 40 + 18 * row)  # top left, below the random line
        cv2.putText(canvas, name, legend, cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLOURS[name], 1, cv2.LINE_AA)
    if not cv2.imwrite(path, canvas):
        raise OSError(f"Could not write {path}")


def score(
    errors: list[torch.Tensor], confidences: list[torch.Tensor], lr_masks: list[torch.Tensor]
) -> tuple[dict, dict]:
    """The sparsification curves and the table (AUCs; the left-right check's density comparison when `lr_masks`) of
    pooled per-pixel `errors` and `confidences` (the pixels with ground truth only)."""
    error, confidence = torch.cat(errors), torch.cat(confidences)
    curves = {
        "confidence": sparsification_curve(error, confidence, bad_threshold=BAD_THRESHOLD),
        "oracle": sparsification_curve(error, -error, bad_threshold=BAD_THRESHOLD),
    }
    curves["random"] = random_curve(error, curves["oracle"]["density"])
    table = {
        name: {"auc_bad_2": sparsification_auc(curve, "bad"), "auc_epe": sparsification_auc(curve, "epe")}
        for name, curve in curves.items()
    }
    table["pixels"] = len(error)
    if lr_masks:
        kept = torch.cat(lr_masks)
        top = torch.argsort(confidence, descending=True, stable=True)[: max(1, int(kept.sum()))]
        table["at_lr_check_density"] = {"density": kept.double().mean().item()} | {
            name: {
                "epe": error[pixels].mean().item(),
                "bad_2": 100 * (error[pixels] > BAD_THRESHOLD).double().mean().item(),
            }
            for name, pixels in (("lr_check", kept), ("confidence", top))
        }
    return curves, table


def print_table(title: str, table: dict) -> None:
    """Markdown tables of [`score`]'s `table`."""
    print(f"\n{title}: {table['pixels']} pixels; AUC over densities 0.05-1.0")
    print("| ranking | bad-2 AUC | EPE AUC | bad-2 AUC / oracle's | bad-2 AUC vs random |")
    print("|---|---|---|---|---|")
    for name in RANKINGS:
        row = table[name]
        ratio = row["auc_bad_2"] / table["oracle"]["auc_bad_2"]
        below = 100 * (1 - row["auc_bad_2"] / table["random"]["auc_bad_2"])
        print(f"| {name} | {row['auc_bad_2']:.2f} | {row['auc_epe']:.3f} | {ratio:.2f}x | {below:.0f}% below |")
    if "at_lr_check_density" in table:
        comparison = table["at_lr_check_density"]
        print(f"\nAt the left-right check's density ({100 * comparison['density']:.1f}% of pixels kept):")
        print("| kept by | EPE | bad-2 (%) |\n|---|---|---|")
        for name in ("lr_check", "confidence"):
            print(f"| {name} | {comparison[name]['epe']:.3f} | {comparison[name]['bad_2']:.2f} |")


def run_pairs(stereo, pairs, options: dict) -> tuple[list, list, list]:
    """Per pair (left, right, ground truth with 0 or non-finite where unknown): the errors, confidences and
    left-right masks of the pixels with ground truth."""
    errors, confidences, lr_masks = [], [], []
    for left, right, target in pairs:
        result = stereo((left, right), **options)
        target = torch.from_numpy(np.nan_to_num(target, nan=0.0, posinf=0.0))
        known = target > 0
        errors.append((result["predicted_disparity"] - target).abs()[known])
        confidences.append(result["confidence"][known])
        if "valid_mask" in result:
            lr_masks.append(result["valid_mask"][known])
    return errors, confidences, lr_masks


def time_confidence(model_path: str, left, right, repeats: int, device: str) -> dict:
    """The model's forward with and without `output_confidence`, alternated `repeats` times on one pair (after a
    warm-up of each): the median times and the confidence's extra time as a fraction of a pass."""
    processor = ViTAStereoImageProcessor.from_pretrained(model_path)
    model = ViTAStereoModel.from_pretrained(model_path).eval().to(device)
    inputs = processor(left, right, return_tensors="pt")
    views = (inputs["pixel_values_left"].to(device), inputs["pixel_values_right"].to(device))
    times = {False: [], True: []}
    with torch.no_grad():
        for repeat in range(repeats + 1):
            for with_confidence in (False, True):
                start = time.perf_counter()
                model(*views, output_confidence=with_confidence)
                if repeat:  # the first round warms up
                    times[with_confidence].append(time.perf_counter() - start)
    plain, with_confidence = (float(np.median(times[flag])) for flag in (False, True))
    return {
        "size": list(views[0].shape[-2:]),
        "pass_s": plain,
        "with_confidence_s": with_confidence,
        "extra_fraction": with_confidence / plain - 1,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a model folder (save_pretrained)")
    parser.add_argument("--scenes-per-kind", type=int, default=4)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--num-iterations", type=int, help="the model's eval_iterations by default")
    parser.add_argument("--no-lr-check", action="store_true", help="skip the left-right check's second pass")
    parser.add_argument("--motorcycle", action="store_true", help="also score Motorcycle (full size)")
    parser.add_argument(
        "--timing-repeats", type=int, default=0, help="also time the confidence on Motorcycle, alternating N times"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="the pipeline's device (e.g. cuda:0)")
    parser.add_argument("--plot", help="write the synthetic split's bad-2 sparsification curves here (PNG)")
    parser.add_argument("--output", help="write the curves and the tables as JSON here")
    args = parser.parse_args(argv)
    if args.scenes_per_kind < 1:
        parser.error("--scenes-per-kind must be at least 1")
    if args.timing_repeats < 0:
        parser.error("--timing-repeats must be at least 0")
    torch.set_num_threads(args.threads)

    count = args.scenes_per_kind * len(SCENE_KINDS)
    records = synthetic_records(None, "eval", count, args.height, args.width, args.max_disparity, scene_mix="kinds")
    stereo = pipeline("stereo-matching", model=args.model, device=args.device)
    options = {"dtype": "float32", "lr_check": not args.no_lr_check}
    if args.num_iterations is not None:
        options["num_iterations"] = args.num_iterations

    def synthetic_pairs():
        for record in records:
            scene = render_synthetic_record(record["synthetic_scene"])
            yield scene.left, scene.right, scene.disparity

    curves, table = score(*run_pairs(stereo, synthetic_pairs(), options))
    print_table(f"{len(records)} held-out synthetic scenes", table)
    results = {"synthetic": {"table": table, "curves": curves}}
    motorcycle = [read_image(MOTORCYCLE / name) for name in ("im0.png", "im1.png")]
    if args.motorcycle:
        ground_truth = read_pfm(MOTORCYCLE / "disp0GT.pfm")
        motorcycle_curves, motorcycle_table = score(*run_pairs(stereo, [(*motorcycle, ground_truth)], options))
        print_table("Motorcycle", motorcycle_table)
        results["motorcycle"] = {"table": motorcycle_table, "curves": motorcycle_curves}
    if args.timing_repeats:
        timing = time_confidence(args.model, *motorcycle, args.timing_repeats, args.device)
        results["timing"] = timing
        print(
            f"\nConfidence time on Motorcycle ({timing['size'][0]}x{timing['size'][1]} padded, medians of "
            f"{args.timing_repeats} alternating runs): pass {timing['pass_s']:.3f} s, with the confidence "
            f"{timing['with_confidence_s']:.3f} s: +{100 * timing['extra_fraction']:.1f}%"
        )

    if args.plot:
        plot_curves(curves, args.plot)
    if args.output:
        with open(args.output, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
