#!/usr/bin/env python
r"""
Scores a predicted disparity map against dense ground truth and draws the picture to judge it at a glance: left
view, ground truth, prediction and error map side by side.

    vitas-hf predict --input examples/data/motorcycle --output predictions/
    python examples/compare_with_ground_truth.py --left examples/data/motorcycle/im0.png \
        --prediction predictions/motorcycle_disp.pfm --ground-truth examples/data/motorcycle/disp0GT.pfm \
        --output predictions/motorcycle_comparison.png

Prints EPE, bad-1, bad-2 and bad-3 (`error > t`, in %) over every pixel with valid ground truth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from vitas_hf import StereoMetrics
from vitas_hf.data.io import read_image, read_pfm
from vitas_hf.disparity import valid_disparity_mask
from vitas_hf.visualization import comparison_panel


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--left", required=True, help="the left view")
    parser.add_argument("--prediction", required=True, help="predicted disparity (.pfm or .npy)")
    parser.add_argument("--ground-truth", required=True, help="ground-truth disparity (.pfm; inf or <= 0 = unknown)")
    parser.add_argument("--output", required=True, help="the comparison picture (PNG); never overwrites an input")
    args = parser.parse_args()

    def read_disparity(path: str) -> np.ndarray:
        array = np.load(path) if path.endswith(".npy") else read_pfm(path)
        return np.asarray(array[..., 0] if array.ndim == 3 else array, dtype=np.float32)

    left, prediction, truth = read_image(args.left), read_disparity(args.prediction), read_disparity(args.ground_truth)
    if Path(args.output).resolve() in {Path(p).resolve() for p in (args.left, args.prediction, args.ground_truth)}:
        print(f"error: --output {args.output} is one of the inputs", file=sys.stderr)
        return 2
    if not (left.shape[:2] == prediction.shape == truth.shape):
        print(
            f"error: sizes differ: left {left.shape[:2]}, prediction {prediction.shape}, truth {truth.shape}",
            file=sys.stderr,
        )
        return 2
    valid = valid_disparity_mask(truth)
    metrics = StereoMetrics(max_disparity=None, thresholds=(1.0, 2.0, 3.0))
    metrics.update(
        torch.from_numpy(prediction)[None],
        torch.from_numpy(np.where(valid, truth, 0))[None],
        torch.from_numpy(valid)[None],
    )
    scores = metrics.compute()
    summary = (
        f"EPE {scores['epe_all']:.2f} px, bad-1 {scores['bad_1_all']:.1f}%, bad-2 {scores['bad_2_all']:.1f}%, "
        f"bad-3 {scores['bad_3_all']:.1f}% over {int(valid.sum())} valid pixels"
    )
    comparison_panel(left, prediction, truth, title=summary).save(args.output)
    print(summary)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
