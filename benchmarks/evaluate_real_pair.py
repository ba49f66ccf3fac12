#!/usr/bin/env python
"""
A ViTAStereo model on a real pair with dense ground truth, side by side with OpenCV's SGBM.

    python benchmarks/evaluate_real_pair.py                       # the shipped model on Motorcycle (full size)
    python benchmarks/evaluate_real_pair.py --model DIR --left im0.png --right im1.png --ground-truth disp0GT.pfm

Three rows: the model (through the `stereo-matching` pipeline, so with the image processor's padding), SGBM
(block 5, 3-way, enough disparities; its holes count as errors, the dense comparison) and SGBM with every hole
filled from its nearer-background neighbour on the row (the smaller of the two nearest valid disparities). Scores:
EPE, bad-1, bad-2, bad-3 (`error > t`, in %) over every pixel with valid ground truth, and the time per pair (the
minimum of `--repeats` runs after a warm-up). Writes `results.json`, `results.md` and `comparison.png` (left view,
ground truth, prediction, error map) to `--output`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from vitas_hf import StereoMatchingPipeline, StereoMetrics, ViTAStereoImageProcessor, ViTAStereoModel, hardware
from vitas_hf.data.io import read_image, read_kitti_disparity, read_pfm
from vitas_hf.visualization import comparison_panel

ROOT = Path(__file__).resolve().parents[1]
MOTORCYCLE = ROOT / "examples" / "data" / "motorcycle"
SHIPPED_MODEL = ROOT / "models" / "vitastereo-small-synthetic"
THRESHOLDS = (1.0, 2.0, 3.0)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=str(SHIPPED_MODEL), help="a saved ViTAStereo folder (default: shipped)")
    parser.add_argument("--left", default=str(MOTORCYCLE / "im0.png"))
    parser.add_argument("--right", default=str(MOTORCYCLE / "im1.png"))
    parser.add_argument("--ground-truth", default=str(MOTORCYCLE / "disp0GT.pfm"), help="PFM, KITTI PNG or .npy")
    parser.add_argument("--num-disparities", type=int, help="SGBM range (default: ground truth max rounded up to 16)")
    parser.add_argument("--num-iterations", type=int, help="GRU iterations (default: config.eval_iterations)")
    parser.add_argument(
        "--dtype",
        default="auto",
        choices=["auto", "float32", "bfloat16"],
        help="the model's compute dtype (auto: bfloat16 where the device computes it natively, else float32)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per method (after one warm-up)")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--output", default="outputs/real_pair", help="folder for results.json/.md, comparison.png")
    return parser.parse_args()


def read_ground_truth(path: str) -> np.ndarray:
    """(H, W) float32 disparity, NaN where unknown."""
    if path.endswith(".pfm"):
        disparity = read_pfm(path)
        disparity = disparity[..., 0] if disparity.ndim == 3 else disparity
    elif path.endswith(".npy"):
        disparity = np.load(path).astype(np.float32)
    else:
        disparity, valid = read_kitti_disparity(path)
        disparity = np.where(valid, disparity, np.nan)
    return np.where(np.isfinite(disparity) & (disparity > 0), disparity, np.nan).astype(np.float32)


def sgbm(left: np.ndarray, right: np.ndarray, num_disparities: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SGBM (block 5, 3-way, P1/P2 = 8/32 * 3 * 25): (disparity, hole mask); holes are 0 in the disparity."""
    block = 5
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disparities,
        blockSize=block,
        P1=8 * 3 * block**2,
        P2=32 * 3 * block**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disparity = matcher.compute(left, right).astype(np.float32) / 16.0
    holes = disparity < 0
    return np.where(holes, 0, disparity), holes


def fill_holes_from_background(disparity: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """Each hole takes the smaller (farther) of the nearest valid disparities to its left and right on its row."""
    height, width = disparity.shape
    columns = np.broadcast_to(np.arange(width), (height, width))
    left_source = np.maximum.accumulate(np.where(holes, -1, columns), axis=1)
    right_source = np.minimum.accumulate(np.where(holes, width, columns)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(height)[:, None]
    from_left = np.where(left_source >= 0, disparity[rows, np.clip(left_source, 0, width - 1)], np.inf)
    from_right = np.where(right_source < width, disparity[rows, np.clip(right_source, 0, width - 1)], np.inf)
    filled = np.where(holes, np.minimum(from_left, from_right), disparity)
    return np.where(np.isfinite(filled), filled, 0).astype(np.float32)


def scores(prediction: np.ndarray, ground_truth: np.ndarray) -> dict[str, float]:
    metrics = StereoMetrics(max_disparity=None, thresholds=THRESHOLDS)
    valid = torch.from_numpy(np.isfinite(ground_truth))
    metrics.update(
        torch.from_numpy(prediction)[None], torch.from_numpy(np.nan_to_num(ground_truth))[None], valid[None]
    )
    result = metrics.compute()
    return {"epe": result["epe_all"], **{f"bad_{t:g}": result[f"bad_{t:g}_all"] for t in THRESHOLDS}}


def timed(function, repeats: int):
    """(the result of the last call, the minimum time of `repeats` calls after one warm-up call)."""
    result = function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, min(times)


def main() -> None:
    args = parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    left, right = read_image(args.left), read_image(args.right)
    ground_truth = read_ground_truth(args.ground_truth)
    if not (left.shape == right.shape and left.shape[:2] == ground_truth.shape):
        raise ValueError(f"sizes differ: left {left.shape}, right {right.shape}, ground truth {ground_truth.shape}")
    num_disparities = args.num_disparities or 16 * math.ceil((np.nanmax(ground_truth) * 1.5) / 16)

    model = ViTAStereoModel.from_pretrained(args.model).eval()
    stereo = StereoMatchingPipeline(model=model, image_processor=ViTAStereoImageProcessor.from_pretrained(args.model))
    output, model_seconds = timed(
        lambda: stereo((left, right), num_iterations=args.num_iterations, dtype=args.dtype), args.repeats
    )
    prediction = output["predicted_disparity"].float().numpy()
    (raw, holes), sgbm_seconds = timed(lambda: sgbm(left, right, num_disparities), args.repeats)
    filled = fill_holes_from_background(raw, holes)

    rows = {
        f"ViTAStereo ({Path(args.model).name}, {args.dtype})": (scores(prediction, ground_truth), model_seconds),
        f"SGBM (block 5, {num_disparities} disparities, holes = errors)": (scores(raw, ground_truth), sgbm_seconds),
        "SGBM, holes filled from the background": (scores(filled, ground_truth), sgbm_seconds),
    }
    pixels = int(np.isfinite(ground_truth).sum())
    lines = [
        f"{Path(args.left).parent.name}, {left.shape[1]}x{left.shape[0]}, {pixels} valid ground-truth pixels "
        f"(dense: every pixel counts), torch threads {torch.get_num_threads()}, "
        f"{hardware.describe_auto_dtype('cpu') if args.dtype == 'auto' else f'dtype: {args.dtype}'}",
        "",
        "| method | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | time per pair (s) |",
        "|---|---|---|---|---|---|",
    ]
    for name, (score, seconds) in rows.items():
        lines.append(
            f"| {name} | {score['epe']:.2f} | {score['bad_1']:.1f} | {score['bad_2']:.1f} | {score['bad_3']:.1f} "
            f"| {seconds:.2f} |"
        )
    output_dir = Path(args.output)
    output_dir.mkdir(parents=True, exist_ok=True)
    results = {name: {**score, "seconds": seconds} for name, (score, seconds) in rows.items()}
    (output_dir / "results.json").write_text(json.dumps({"pair": args.left, "results": results}, indent=2) + "\n")
    (output_dir / "results.md").write_text("\n".join(lines) + "\n")
    model_score = rows[next(iter(rows))][0]
    title = f"ViTAStereo: EPE {model_score['epe']:.2f} px, bad-2 {model_score['bad_2']:.1f}%"
    comparison_panel(left, prediction, ground_truth, title=title).save(output_dir / "comparison.png")
    print("\n".join(lines))
    print(f"wrote {output_dir / 'results.json'}, results.md and comparison.png")


if __name__ == "__main__":
    main()
