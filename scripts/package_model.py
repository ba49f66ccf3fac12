#!/usr/bin/env python
"""
Packages a trained ViTAStereo folder (a training run's `best/` or `final/`) as a shipped model: `config.json`,
`model.safetensors` and `preprocessor_config.json`. Weights are stored in float32, or with `--storage-dtype float16`
in half the bytes (the config keeps `dtype: float32`, so `from_pretrained` still runs the model in float32). Checks
before it finishes that the stored model is as accurate as the trained one on held-out synthetic scenes: the mean
change of the disparity, and the change of the end-point error against the ground truth (rounding the weights to
float16 flips some ambiguous pixels near edges, as often to the better as to the worse: the share of pixels that
move by more than 1 px is reported, but accuracy is what decides).

    python scripts/package_model.py --model outputs/synthetic_stage1/best --output models/vitastereo-small-synthetic

An existing model card (`README.md`) in `--output` is kept; other files there are replaced only with `--overwrite`.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import torch

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.data.datasets import StereoTransform, load_stereo_records

PACKAGED_FILES = ("config.json", "model.safetensors", "preprocessor_config.json")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="the trained folder (save_pretrained output)")
    parser.add_argument("--output", required=True, help="the shipped model's folder")
    parser.add_argument("--overwrite", action="store_true", help="replace packaged files already in --output")
    parser.add_argument("--storage-dtype", default="float32", choices=("float32", "float16"))
    parser.add_argument("--check-scenes", type=int, default=8, help="held-out synthetic scenes for the check")
    parser.add_argument("--tolerance", type=float, default=0.05, help="largest mean disparity change allowed (px)")
    parser.add_argument(
        "--epe-tolerance", type=float, default=0.02, help="largest end-point error increase allowed (px)"
    )
    args = parser.parse_args()

    output = Path(args.output)
    existing = [name for name in PACKAGED_FILES if (output / name).exists()]
    if existing and not args.overwrite:
        print(
            f"error: {output} already holds {', '.join(existing)}; pass --overwrite to replace them", file=sys.stderr
        )
        return 2
    trained = ViTAStereoModel.from_pretrained(args.model, dtype=torch.float32).eval()
    output.mkdir(parents=True, exist_ok=True)
    copy.deepcopy(trained).to(getattr(torch, args.storage_dtype)).save_pretrained(output)
    config_path = output / "config.json"
    config = json.loads(config_path.read_text())
    config["dtype"] = "float32"  # run in float32 whatever the storage
    config_path.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    ViTAStereoImageProcessor.for_model(trained.config).save_pretrained(output)

    shipped = ViTAStereoModel.from_pretrained(output).eval()
    if next(shipped.parameters()).dtype != torch.float32:
        raise RuntimeError(f"{output} does not load in float32")
    records = load_stereo_records("synthetic", None, "eval", num_samples=args.check_scenes, height=256, width=512)
    batch = StereoTransform()(records[:])
    left, right = torch.stack(batch["left"]), torch.stack(batch["right"])
    ground_truth = torch.stack(batch["disparity"])
    with torch.inference_mode():
        before = trained(left, right).predicted_disparity
        after = shipped(left, right).predicted_disparity
    difference = (before - after).abs()
    epe_before, epe_after = ((before - ground_truth).abs().mean().item(), (after - ground_truth).abs().mean().item())
    changed = (difference > 1).float().mean().item()
    print(
        f"packaged {output}: {args.storage_dtype} storage changes the disparity by {difference.mean().item():.4f} px "
        f"on average (largest {difference.max().item():.2f} px; {100 * changed:.3f}% of pixels by more than 1 px); "
        f"EPE on {args.check_scenes} held-out scenes {epe_before:.4f} -> {epe_after:.4f} px"
    )
    if not (difference.mean() <= args.tolerance and epe_after - epe_before <= args.epe_tolerance):
        raise RuntimeError(
            f"{args.storage_dtype} storage changes the predictions more than --tolerance / --epe-tolerance allow"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
