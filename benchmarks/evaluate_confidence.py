#!/usr/bin/env python
r"""
How well the model's confidence (`result["confidence"]`) ranks its own errors, on the held-out synthetic split
(`synthetic_records(scene_mix="kinds")`'s evaluation scenes: exact ground truth, never a training seed): the
sparsification curves (EPE and bad-2 of the pixels kept at each density, the least confident removed first) and
their areas (AUC), beside the oracle's (pixels removed by their true error) and random removal's (the all-pixel
value at every density, its expectation); and the left-right check's mask (`lr_check`, a second pass) scored at its
own density, beside the confidence's best pixels at that density.

    python benchmarks/evaluate_confidence.py --model models/vitastereo-small-synthetic \
        --scenes-per-kind 4 --height 224 --width 512 --max-disparity 112 --threads 2 \
        --plot outputs/confidence_sparsification.png --output outputs/confidence.json

Pixels of every scene are pooled (each with ground truth). Float32, the model's evaluation iterations.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import torch
from transformers import pipeline

import vitas_hf  # noqa: F401  (registers the stereo-matching pipeline)
from vitas_hf.confidence import sparsification_auc, sparsification_curve
from vitas_hf.data.synthetic import SCENE_KINDS, render_synthetic_record, synthetic_records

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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a model folder (save_pretrained)")
    parser.add_argument("--scenes-per-kind", type=int, default=4)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--num-iterations", type=int, help="the model's eval_iterations by default")
    parser.add_argument("--no-lr-check", action="store_true", help="skip the left-right check's second pass")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="the pipeline's device (e.g. cuda:0)")
    parser.add_argument("--plot", help="write the bad-2 sparsification curves here (PNG)")
    parser.add_argument("--output", help="write the curves and the table as JSON here")
    args = parser.parse_args(argv)
    if args.scenes_per_kind < 1:
        parser.error("--scenes-per-kind must be at least 1")
    torch.set_num_threads(args.threads)

    count = args.scenes_per_kind * len(SCENE_KINDS)
    records = synthetic_records(None, "eval", count, args.height, args.width, args.max_disparity, scene_mix="kinds")
    stereo = pipeline("stereo-matching", model=args.model, device=args.device)
    options = {"dtype": "float32", "lr_check": not args.no_lr_check}
    if args.num_iterations is not None:
        options["num_iterations"] = args.num_iterations
    errors, confidences, lr_masks = [], [], []
    for record in records:
        scene = render_synthetic_record(record["synthetic_scene"])
        result = stereo((scene.left, scene.right), **options)
        target = torch.from_numpy(scene.disparity)
        known = target > 0
        errors.append((result["predicted_disparity"] - target).abs()[known])
        confidences.append(result["confidence"][known])
        if "valid_mask" in result:
            lr_masks.append(result["valid_mask"][known])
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
    print(f"{len(records)} scenes, {len(error)} pixels; AUC over densities 0.05-1.0")
    print("| ranking | bad-2 AUC | EPE AUC | bad-2 AUC / oracle's | bad-2 AUC vs random |")
    print("|---|---|---|---|---|")
    for name in RANKINGS:
        row = table[name]
        ratio = row["auc_bad_2"] / table["oracle"]["auc_bad_2"]
        below = 100 * (1 - row["auc_bad_2"] / table["random"]["auc_bad_2"])
        print(f"| {name} | {row['auc_bad_2']:.2f} | {row['auc_epe']:.3f} | {ratio:.2f}x | {below:.0f}% below |")

    if lr_masks:
        kept = torch.cat(lr_masks)
        density = kept.double().mean().item()
        top = torch.argsort(confidence, descending=True, stable=True)[: max(1, int(kept.sum()))]
        comparison = {
            "density": density,
            "lr_check": {
                "epe": error[kept].mean().item(),
                "bad_2": 100 * (error[kept] > BAD_THRESHOLD).double().mean().item(),
            },
            "confidence": {
                "epe": error[top].mean().item(),
                "bad_2": 100 * (error[top] > BAD_THRESHOLD).double().mean().item(),
            },
        }
        table["at_lr_check_density"] = comparison
        print(f"\nAt the left-right check's density ({100 * density:.1f}% of pixels kept):")
        print("| kept by | EPE | bad-2 (%) |\n|---|---|---|")
        for name in ("lr_check", "confidence"):
            print(f"| {name} | {comparison[name]['epe']:.3f} | {comparison[name]['bad_2']:.2f} |")

    if args.plot:
        plot_curves(curves, args.plot)
    if args.output:
        with open(args.output, "w") as file:
            json.dump({"table": table, "curves": curves}, file, indent=2)


if __name__ == "__main__":
    main()
