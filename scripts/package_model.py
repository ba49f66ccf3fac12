#!/usr/bin/env python
"""
Packages a trained ViTAStereo folder (a training run's `best/` or `final/`) as a shipped model: `config.json`,
`model.safetensors` and `preprocessor_config.json`. Weights are stored in float32, or with `--storage-dtype float16`
in half the bytes (the config keeps `dtype: float32`, so `from_pretrained` still runs the model in float32). Checks
before it finishes that the stored model predicts what the trained one does on held-out synthetic scenes: the mean
change, and how many pixels move by more than 1 px (rounding the weights to float16 flips ambiguous pixels near
edges: 0.6% of them for the shipped model, which is why it is stored in float32).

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
    parser.add_argument("--check-scenes", type=int, default=2, help="held-out synthetic scenes for the check")
    parser.add_argument("--tolerance", type=float, default=0.05, help="largest mean disparity change allowed (px)")
    parser.add_argument(
        "--max-changed-fraction", type=float, default=0.005, help="largest fraction of pixels allowed to move > 1 px"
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
    ViTAStereoImageProcessor(pad_multiple=trained.config.padding_multiple).save_pretrained(output)

    shipped = ViTAStereoModel.from_pretrained(output).eval()
    if next(shipped.parameters()).dtype != torch.float32:
        raise RuntimeError(f"{output} does not load in float32")
    records = load_stereo_records("synthetic", None, "eval", num_samples=args.check_scenes, height=256, width=512)
    batch = StereoTransform()(records[:])
    left, right = torch.stack(batch["left"]), torch.stack(batch["right"])
    with torch.inference_mode():
        difference = (trained(left, right).predicted_disparity - shipped(left, right).predicted_disparity).abs()
    changed = (difference > 1).float().mean().item()
    print(
        f"packaged {output}: {args.storage_dtype} storage changes the disparity by {difference.mean().item():.4f} px on average "
        f"(largest {difference.max().item():.2f} px; {100 * changed:.3f}% of pixels by more than 1 px)"
    )
    if not (difference.mean() <= args.tolerance and changed <= args.max_changed_fraction):
        raise RuntimeError(
            f"{args.storage_dtype} storage changes the predictions more than --tolerance / --max-changed-fraction"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
