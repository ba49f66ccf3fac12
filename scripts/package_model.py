#!/usr/bin/env python
"""
Packages a trained ViTAStereo folder (a training run's `best/` or `final/`) as a shipped model: `config.json`,
`model.safetensors` stored in float16 (half the bytes; the config keeps `dtype: float32`, so `from_pretrained` runs
it in float32), and `preprocessor_config.json`. Checks before it finishes that the stored model predicts what the
trained one does on held-out synthetic scenes, and reports the largest difference.

    python scripts/package_model.py --model outputs/synthetic_stage1/best --output models/vitastereo-small-synthetic

An existing model card (`README.md`) in `--output` is kept; other files there are replaced only with `--overwrite`.
"""

from __future__ import annotations

import argparse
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
    parser.add_argument("--check-scenes", type=int, default=2, help="held-out synthetic scenes for the check")
    parser.add_argument("--tolerance", type=float, default=0.05, help="largest allowed disparity change (px)")
    args = parser.parse_args()

    output = Path(args.output)
    existing = [name for name in PACKAGED_FILES if (output / name).exists()]
    if existing and not args.overwrite:
        print(f"error: {output} already holds {', '.join(existing)}; pass --overwrite to replace them", file=sys.stderr)
        return 2
    trained = ViTAStereoModel.from_pretrained(args.model, dtype=torch.float32).eval()
    output.mkdir(parents=True, exist_ok=True)
    trained.to(torch.float16).save_pretrained(output)
    config_path = output / "config.json"
    config = json.loads(config_path.read_text())
    config["dtype"] = "float32"  # stored in float16, run in float32
    config_path.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    ViTAStereoImageProcessor(pad_multiple=trained.config.padding_multiple).save_pretrained(output)

    trained.to(torch.float32)
    shipped = ViTAStereoModel.from_pretrained(output).eval()
    if next(shipped.parameters()).dtype != torch.float32:
        raise RuntimeError(f"{output} does not load in float32")
    records = load_stereo_records("synthetic", None, "eval", num_samples=args.check_scenes, height=256, width=512)
    batch = StereoTransform()(records[:])
    left, right = torch.stack(batch["left"]), torch.stack(batch["right"])
    with torch.inference_mode():
        difference = (trained(left, right).predicted_disparity - shipped(left, right).predicted_disparity).abs().max()
    print(f"packaged {output}: largest disparity change from float16 storage {difference.item():.4f} px")
    if not difference <= args.tolerance:
        raise RuntimeError(f"float16 storage changes the disparity by {difference.item():.4f} px (> {args.tolerance})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
