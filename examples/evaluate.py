#!/usr/bin/env python
r"""
Evaluate a ViTAStereo checkpoint (a folder saved with `save_pretrained`, e.g. `runs/kitti/best`) on a dataset split
and report the paper's columns: EPE, D1-all, bad-2/3/4/5 over non-occluded and all pixels, and time per pair.

    accelerate launch examples/evaluate.py --model_name_or_path runs/kitti/best --dataset kitti \
        --data_root /data/KITTI --split eval --output_dir results/kitti_eval

Writes `metrics.json` (every metric, pooled and per-image mean), `metrics.md` (the table) and `per_image.jsonl` to
`--output_dir`. See docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from accelerate import Accelerator

from vitas_hf import ViTAStereoModel
from vitas_hf.cli import UsageError, check_model_source, refused_input, run_script
from vitas_hf.commands.arguments import (
    ArgumentParser,
    add_dataset_reader_arguments,
    dataset_reader_options,
    positive_float,
    positive_int,
)
from vitas_hf.data.datasets import (
    DATASET_READERS,
    SPLITS,
    StereoTransform,
    collate_stereo_batch,
    load_stereo_records,
    split_mismatched_files,
    split_missing_files,
)
from vitas_hf.evaluation import evaluate_stereo, seconds_per_pair
from vitas_hf.metrics import StereoMetrics

RESULT_FILES = ("metrics.json", "metrics.md", "per_image.jsonl")
TABLE_COLUMNS = [
    ("EPE (px)", "epe_all"),
    ("D1-all (%)", "d1_all"),
    *[(f"bad-{t} {region} (%)", f"bad_{t}_{region}") for t in (2, 3, 4, 5) for region in ("noc", "all")],
]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model_name_or_path", required=True, help="a folder saved with save_pretrained")
    parser.add_argument("--dataset", required=True, choices=sorted(DATASET_READERS))
    parser.add_argument("--data_root", help="the dataset's root folder (not for 'synthetic': its scenes are rendered)")
    parser.add_argument("--split", default="eval", choices=SPLITS, help="the paper's evaluation split by default")
    add_dataset_reader_arguments(parser)
    parser.add_argument("--max_samples", type=positive_int, help="evaluate the first N pairs only")
    parser.add_argument(
        "--num_iterations", type=positive_int, help="refinement iterations (default: the model's eval_iterations)"
    )
    parser.add_argument(
        "--max_disparity", type=positive_float, help="ground truth limit (default: the model's max_disparity)"
    )
    parser.add_argument(
        "--inclusive_thresholds",
        action="store_true",
        help="count error >= t (released code) instead of error > t (KITTI devkit)",
    )
    parser.add_argument("--skip_bad_samples", action="store_true", help="skip and count missing or corrupt pairs")
    parser.add_argument("--mixed_precision", choices=("no", "fp16", "bf16"))
    parser.add_argument("--output_dir", required=True, help=f"where {', '.join(RESULT_FILES)} are written")
    parser.add_argument("--overwrite", action="store_true", help="replace the results of an earlier evaluation there")
    args = parser.parse_args(argv)
    check_model_source(args.model_name_or_path, "--model_name_or_path")
    if args.data_root is None and args.dataset != "synthetic":
        parser.error("--data_root is required for datasets other than 'synthetic'")
    check_output_dir(Path(args.output_dir), args.overwrite)
    return args


def check_output_dir(output_dir: Path, overwrite: bool) -> None:
    """Refuses, before anything runs, an `--output_dir` that is not a folder, or one holding an earlier evaluation's
    results (unless `--overwrite`)."""
    if output_dir.exists() and not output_dir.is_dir():
        raise UsageError(f"--output_dir {output_dir} is a file; give a folder for {', '.join(RESULT_FILES)}")
    earlier = [name for name in RESULT_FILES if (output_dir / name).exists()]
    if earlier and not overwrite:
        raise UsageError(
            f"--output_dir {output_dir} holds an earlier evaluation ({', '.join(earlier)}); pass --overwrite to "
            "replace it, or choose another folder"
        )


def markdown_table(name: str, results: dict) -> str:
    header = ["Split", "Pairs", *[title for title, _ in TABLE_COLUMNS], "Time (s/pair)"]
    rows = []
    for label, prefix in (("pooled", ""), ("mean of images", "image_mean_")):
        values = [f"{results[prefix + key]:.2f}" for _, key in TABLE_COLUMNS]
        rows.append([f"{name} ({label})", str(results["num_images"]), *values, f"{results['seconds_per_pair']:.3f}"])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows]) + "\n"


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    accelerator = Accelerator(**({} if args.mixed_precision is None else {"mixed_precision": args.mixed_precision}))
    options = dataset_reader_options(args.dataset, args)
    with refused_input():  # an unknown dataset, a missing folder, no frames: the message says which
        records = load_stereo_records(args.dataset, args.data_root, args.split, **options)
    records, missing = split_missing_files(records)
    records, mismatched = split_mismatched_files(records)
    missing += mismatched
    if missing and not args.skip_bad_samples:
        raise UsageError(f"{len(missing)} bad pair(s), e.g. {missing[0]} (--skip_bad_samples skips them)")
    if len(records) == 0:
        raise UsageError(f"no usable pairs left in {args.dataset} ({args.split})")
    if args.max_samples:
        records = records.select(range(min(args.max_samples, len(records))))
    loader = torch.utils.data.DataLoader(
        records.with_transform(StereoTransform(skip_bad_samples=args.skip_bad_samples)),
        batch_size=1,
        collate_fn=collate_stereo_batch,
    )
    with refused_input(f"cannot load a model from {args.model_name_or_path}: "):
        model = ViTAStereoModel.from_pretrained(args.model_name_or_path).eval()
    model, loader = accelerator.prepare(model, loader)
    config = accelerator.unwrap_model(model).config

    metrics = StereoMetrics(
        max_disparity=args.max_disparity or config.max_disparity, inclusive_thresholds=args.inclusive_thresholds
    )
    rows = evaluate_stereo(model, loader, accelerator, metrics, args.num_iterations)
    no_ground_truth = sum(row.get("no_ground_truth", False) for row in rows)
    if all(row["error"] is not None or row["no_ground_truth"] for row in rows):
        raise UsageError(
            f"none of the {len(rows)} pairs can be measured: each is unreadable or has no valid ground-truth pixel "
            f"(0 < disparity < {metrics.max_disparity})"
        )
    results = metrics.compute()
    results["seconds_per_pair"] = seconds_per_pair(rows)
    results["bad_samples"] = len(missing) + sum(row["error"] is not None for row in rows)
    results["no_ground_truth"] = no_ground_truth
    results["settings"] = {
        "model": args.model_name_or_path,
        "dataset": args.dataset,
        "split": args.split,
        "num_iterations": args.num_iterations or config.eval_iterations,
        "max_disparity": metrics.max_disparity,
        "thresholds": ">=" if args.inclusive_thresholds else ">",
        "mixed_precision": accelerator.mixed_precision,
        "device": str(accelerator.device),
        "num_processes": accelerator.num_processes,
    }
    if accelerator.is_main_process:
        output_dir = Path(args.output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        table = markdown_table(f"{args.dataset} {args.split}", results)
        (output_dir / "metrics.json").write_text(json.dumps(results, indent=2) + "\n")
        (output_dir / "metrics.md").write_text(table)
        (output_dir / "per_image.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
        print(table, end="")
        if results["bad_samples"]:
            print(f"skipped {results['bad_samples']} bad pair(s); see per_image.jsonl")
        if no_ground_truth:
            print(f"left out {no_ground_truth} pair(s) without a valid ground-truth pixel; see per_image.jsonl")
    return results


if __name__ == "__main__":
    run_script(main)  # a refusal, before anything was written: one line, exit code 2
