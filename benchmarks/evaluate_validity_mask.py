"""
How much the left-right check's `valid_mask` keeps, and how good the kept pixels are: the pipeline with `lr_check`
on held-out synthetic scenes (the `eval` split of `vitas_hf.data.synthetic`) and on Motorcycle, in float32.

    python benchmarks/evaluate_validity_mask.py --scenes 8 --threshold 1

Prints a markdown table: the share of ground-truth pixels kept, bad-2 (share of pixels off by more than 2 px) and EPE
on all pixels, on the kept ones and on the rejected ones. The threshold is the default 1 px, not tuned on this data.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from transformers import pipeline

import vitas_hf  # noqa: F401 (registers the task)
from vitas_hf.data import read_image, read_pfm
from vitas_hf.data.synthetic import render_synthetic_record, synthetic_records

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "vitastereo-small-synthetic"
MOTORCYCLE = ROOT / "examples" / "data" / "motorcycle"


def statistics(disparity: np.ndarray, truth: np.ndarray, known: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Sums over one pair: known pixels, kept ones, bad-2 and error over all / kept / rejected."""
    error = np.abs(disparity - np.where(known, truth, 0))
    bad = (error > 2) & known
    kept = kept & known
    rejected = known & ~kept
    return np.array(
        [
            known.sum(),
            kept.sum(),
            bad.sum(),
            (bad & kept).sum(),
            (bad & rejected).sum(),
            error[known].sum(),
            error[kept].sum(),
            error[rejected].sum(),
        ],
        dtype=np.float64,
    )


def row(name: str, sums: np.ndarray) -> str:
    known, kept, bad, bad_kept, bad_rejected, error, error_kept, error_rejected = sums
    rejected = known - kept
    return (
        f"| {name} | {100 * kept / known:.1f}% | {100 * bad / known:.1f}% | {100 * bad_kept / kept:.1f}% | "
        f"{100 * bad_rejected / max(rejected, 1):.1f}% | {error / known:.2f} | {error_kept / kept:.2f} | "
        f"{error_rejected / max(rejected, 1):.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--model", default=str(MODEL))
    parser.add_argument("--scenes", type=int, default=8, help="held-out synthetic scenes (256 x 512)")
    parser.add_argument("--threshold", type=float, default=1.0, help="left-right threshold in pixels")
    args = parser.parse_args()

    stereo = pipeline("stereo-matching", model=args.model, device="cpu")
    synthetic = np.zeros(8)
    for record in synthetic_records(None, "eval", num_samples=args.scenes, height=256, width=512):
        scene = render_synthetic_record(record["synthetic_scene"])
        with torch.inference_mode():
            result = stereo((scene.left, scene.right), lr_check=args.threshold)
        synthetic += statistics(
            result["predicted_disparity"].numpy(), scene.disparity, scene.valid, result["valid_mask"].numpy()
        )
    truth = read_pfm(MOTORCYCLE / "disp0GT.pfm")
    with torch.inference_mode():
        result = stereo(
            (read_image(MOTORCYCLE / "im0.png"), read_image(MOTORCYCLE / "im1.png")), lr_check=args.threshold
        )
    motorcycle = statistics(
        result["predicted_disparity"].numpy(), truth, np.isfinite(truth), result["valid_mask"].numpy()
    )

    print(f"left-right threshold {args.threshold:g} px, {args.model}, float32")
    print("| pairs | kept | bad-2 all | bad-2 kept | bad-2 rejected | EPE all | EPE kept | EPE rejected |")
    print("|---|---|---|---|---|---|---|---|")
    print(row(f"synthetic eval, {args.scenes} scenes 256 x 512", synthetic))
    print(row("Motorcycle 741 x 500", motorcycle))


if __name__ == "__main__":
    main()
