#!/usr/bin/env python
r"""
Does the model's resolution lose thin structures? The same held-out synthetic scenes (`synthetic_records(scene_mix=
"kinds")`'s evaluation split, never a training seed) are predicted as rendered (1x) and enlarged `s` times (bicubic
views; the prediction is shrunk back by area averaging and divided by `s`), then scored against the same 1x ground
truth on every pixel, on thin-structure pixels and on depth-edge pixels. Where 2x scores far better on thin pixels,
structures narrower than the back end's 1/4-resolution grid are what is lost; where it does not, the model does not
see them at any resolution.

    python benchmarks/evaluate_resolution.py --model models/vitastereo-small-synthetic --kinds thin edges \
        --scenes-per-kind 4 --height 224 --width 512 --max-disparity 56 --scales 1 2 --picture resolution.png

`--max-disparity` bounds the 1x scenes so that the enlarged ones stay inside the model's disparity range (enlarging
multiplies the disparities). `--picture` writes, for the first scene of the first kind, the left view, the ground
truth and per scale the prediction and its error map. Float32, the model's evaluation iterations.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import PIL.Image
import torch
from transformers import pipeline

import vitas_hf  # noqa: F401  (registers the stereo-matching pipeline)
from vitas_hf.data.synthetic import SCENE_KINDS, render_synthetic_record, synthetic_records
from vitas_hf.disparity import depth_edge_mask
from vitas_hf.metrics import StereoMetrics
from vitas_hf.visualization import colorize_disparity, colorize_error

REGIONS = ("all", "thin", "edge")


def predict_at_scale(stereo, left: np.ndarray, right: np.ndarray, scale: int) -> np.ndarray:
    """(H, W) disparity of the pair enlarged `scale` times (bicubic), shrunk back to (H, W) and to 1x pixels."""
    height, width = left.shape[:2]
    if scale == 1:
        return np.asarray(stereo((left, right))["predicted_disparity"], dtype=np.float32)
    size = (width * scale, height * scale)
    views = [cv2.resize(view, size, interpolation=cv2.INTER_CUBIC) for view in (left, right)]
    enlarged = np.asarray(stereo(tuple(views))["predicted_disparity"], dtype=np.float32)
    return cv2.resize(enlarged, (width, height), interpolation=cv2.INTER_AREA) / scale


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="model folder (save_pretrained)")
    parser.add_argument("--kinds", nargs="+", default=["thin", "edges"], choices=SCENE_KINDS)
    parser.add_argument("--scenes-per-kind", type=int, default=4)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=56.0)
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--edge-jump", type=float, default=1.0)
    parser.add_argument("--edge-radius", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="the pipeline's device (e.g. cuda:0)")
    parser.add_argument("--picture", help="write the first scene's predictions and error maps here (PNG)")
    parser.add_argument("--output", help="write the table as JSON here")
    args = parser.parse_args(argv)
    if any(scale < 1 for scale in args.scales):
        parser.error(f"--scales must be positive integers, got {args.scales}")
    torch.set_num_threads(args.threads)

    count = args.scenes_per_kind * len(SCENE_KINDS)
    records = synthetic_records(None, "eval", count, args.height, args.width, args.max_disparity, scene_mix="kinds")
    scenes = [render_synthetic_record(record["synthetic_scene"]) for record in records]
    scenes = [scene for scene in scenes if scene.kind in args.kinds]
    stereo = pipeline("stereo-matching", model=args.model, device=args.device, dtype="float32")
    metrics = {(scale, region): StereoMetrics(max_disparity=None) for scale in args.scales for region in REGIONS}
    tiles = []
    for index, scene in enumerate(scenes):
        target = torch.from_numpy(scene.disparity)
        masks = {
            "all": torch.ones_like(target, dtype=torch.bool),
            "thin": torch.from_numpy(scene.thin_structure),
            "edge": depth_edge_mask(target, args.edge_jump, args.edge_radius),
        }
        if index == 0:
            scale_max = float(np.percentile(scene.disparity, 99))
            tiles += [scene.left, np.asarray(colorize_disparity(scene.disparity, scale_max))]
        for scale in args.scales:
            prediction = predict_at_scale(stereo, scene.left, scene.right, scale)
            for region, mask in masks.items():
                if mask.any():
                    metrics[scale, region].update(torch.from_numpy(prediction), target, mask)
            if index == 0:
                error = np.abs(prediction - scene.disparity)
                tiles += [np.asarray(colorize_disparity(prediction, scale_max)), np.asarray(colorize_error(error))]

    table = {}
    print(f"{len(scenes)} scenes ({', '.join(args.kinds)}), {args.height}x{args.width}, {args.model}")
    print("| scale | " + " | ".join(f"{region}: EPE, bad-1, bad-2" for region in REGIONS) + " |")
    print("|---|" + "---|" * len(REGIONS))
    for scale in args.scales:
        row = {}
        for region in REGIONS:
            values = metrics[scale, region].compute()
            row[region] = {name: values[f"{name}_all"] for name in ("epe", "bad_1", "bad_2")}
        table[scale] = row
        cells = [f"{row[r]['epe']:.2f}, {row[r]['bad_1']:.1f}, {row[r]['bad_2']:.1f}" for r in REGIONS]
        print(f"| {scale}x | " + " | ".join(cells) + " |")
    if args.picture:
        rows = [np.concatenate(tiles[i : i + 2], axis=1) for i in range(0, len(tiles), 2)]
        PIL.Image.fromarray(np.concatenate(rows, axis=0)).save(args.picture)
        print(f"wrote {args.picture}: left view | ground truth, then per scale prediction | error (white >= 8 px)")
    if args.output:
        with open(args.output, "w") as file:
            json.dump(table, file, indent=2)


if __name__ == "__main__":
    main()
