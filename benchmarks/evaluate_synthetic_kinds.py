#!/usr/bin/env python
r"""
The synthetic validation split by scene kind: EPE, bad-1 and bad-2 over every pixel, on thin-structure pixels and on
depth-edge pixels, for each model given, on the same held-out scenes (`synthetic_records(scene_mix="kinds")`'s
evaluation split: the first model's `layers` validation scenes and each new kind's own seeds; never a training seed,
never an evaluation pair).

    python benchmarks/evaluate_synthetic_kinds.py --model models/vitastereo-small-synthetic outputs/run/final \
        --scenes-per-kind 4 --height 224 --width 512 --max-disparity 112 --threads 2

Edge pixels: within `--edge-radius` px of a depth discontinuity (a 4-neighbour whose disparity differs by more
than `--edge-jump` px). Float32, the model's evaluation iterations.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from transformers import pipeline

import vitas_hf  # noqa: F401  (registers the stereo-matching pipeline)
from vitas_hf.data.synthetic import SCENE_KINDS, render_synthetic_record, synthetic_records
from vitas_hf.disparity import depth_edge_mask
from vitas_hf.metrics import StereoMetrics

REGIONS = ("all", "thin", "edge")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", required=True, help="model folders (save_pretrained)")
    parser.add_argument("--scenes-per-kind", type=int, default=4)
    parser.add_argument(
        "--skip-scenes-per-kind",
        type=int,
        default=0,
        help="leave out the first K scenes of each kind: a second held-out set, disjoint from the first K",
    )
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--edge-jump", type=float, default=1.0)
    parser.add_argument("--edge-radius", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="the pipeline's device (e.g. cuda:0)")
    parser.add_argument(
        "--gross-thresholds",
        nargs="+",
        type=float,
        default=(),
        metavar="T",
        help="also print, for each T, the share of all pixels more than T px off and their share of the L1 error sum",
    )
    parser.add_argument("--output", help="write the table as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    if args.scenes_per_kind < 1 or args.skip_scenes_per_kind < 0:
        parser.error("--scenes-per-kind must be at least 1 and --skip-scenes-per-kind at least 0")
    skipped = args.skip_scenes_per_kind * len(SCENE_KINDS)  # the split interleaves the kinds: 5 n records = n each
    count = skipped + args.scenes_per_kind * len(SCENE_KINDS)
    records = synthetic_records(None, "eval", count, args.height, args.width, args.max_disparity, scene_mix="kinds")
    records = records[skipped:]
    scenes = [render_synthetic_record(record["synthetic_scene"]) for record in records]
    results = {}
    for folder in args.model:
        stereo = pipeline("stereo-matching", model=folder, device=args.device)
        kinds = (*SCENE_KINDS, "all")
        metrics = {(kind, region): StereoMetrics(max_disparity=None) for kind in kinds for region in REGIONS}
        measured, errors = set(), []
        for scene in scenes:
            prediction = torch.as_tensor(np.asarray(stereo((scene.left, scene.right))["predicted_disparity"]))
            target = torch.from_numpy(scene.disparity)
            errors.append((prediction - target).abs()[target > 0])
            masks = {
                "all": torch.ones_like(target, dtype=torch.bool),
                "thin": torch.from_numpy(scene.thin_structure),
                "edge": depth_edge_mask(target, args.edge_jump, args.edge_radius),
            }
            for region, mask in masks.items():
                if mask.any():
                    for kind in (scene.kind, "all"):
                        metrics[kind, region].update(prediction, target, mask)
                        measured.add((kind, region))
        table = {}
        for (kind, region), metric in metrics.items():
            if (kind, region) in measured:
                values = metric.compute()
                table[f"{kind}/{region}"] = {name: values[f"{name}_all"] for name in ("epe", "bad_1", "bad_2")}
        errors = torch.cat(errors).double()
        for threshold in args.gross_thresholds:
            gross = errors > threshold
            table[f"gross/{threshold:g}"] = {
                "pixels": 100 * gross.double().mean().item(),
                "l1_sum": 100 * (errors[gross].sum() / errors.sum()).item(),
            }
        results[folder] = table

    names = list(results)
    print("| kind / pixels | " + " | ".join(f"{n}: EPE, bad-1, bad-2" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for key in (key for key in results[names[0]] if not key.startswith("gross/")):
        cells = []
        for name in names:
            row = results[name].get(key)
            cells.append("-" if row is None else f"{row['epe']:.2f}, {row['bad_1']:.1f}, {row['bad_2']:.1f}")
        print(f"| {key} | " + " | ".join(cells) + " |")
    if args.gross_thresholds:
        print(
            "\n| pixels more than T px off | " + " | ".join(f"{n}: % of pixels, % of the L1 sum" for n in names) + " |"
        )
        print("|---|" + "---|" * len(names))
        for threshold in args.gross_thresholds:
            rows = [results[name][f"gross/{threshold:g}"] for name in names]
            print(
                f"| {threshold:g} px | "
                + " | ".join(f"{row['pixels']:.1f}, {row['l1_sum']:.1f}" for row in rows)
                + " |"
            )
    if args.output:
        with open(args.output, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
