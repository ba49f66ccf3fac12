#!/usr/bin/env python
r"""
Gives an IGEV-backed ViTAStereo a fresh recurrent refinement, to be trained again on its own initial estimate
(docs/training.md, "Does the refinement learn?"): the context network, the ConvGRUs and the convex upsampling they
drive are initialised as the released IGEV-Stereo initialises them ([`IGEVBackend.reset_refinement`]), then the
context network's BatchNorm statistics are measured on synthetic training scenes
([`vitas_hf.training.calibrate_batch_norm`]), so that they normalise under the recipe's BatchNorm freeze instead of
passing activations through unscaled. The backbone, the adapter and the initial estimate keep their weights.

    python scripts/reset_refinement.py --model models/vitastereo-small-synthetic --output outputs/fresh_refinement \
        --scenes 32 --height 224 --width 512 --max-disparity 112

Then train with `examples/finetune_kitti.py --model_name_or_path outputs/fresh_refinement --train_refinement_only`.
The scenes are the `kinds` mix's training split (never an evaluation scene or pair); `--seed` fixes the new weights.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tqdm.auto import tqdm

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.data.synthetic import render_synthetic_record, synthetic_records
from vitas_hf.errors import UsageError
from vitas_hf.training import calibrate_batch_norm


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="an IGEV-backed model folder (save_pretrained)")
    parser.add_argument("--output", required=True, help="a new folder for the model with the fresh refinement")
    parser.add_argument("--scenes", type=int, default=32, help="synthetic training scenes for the BatchNorm statistics")
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    output = Path(args.output)
    if output.exists():
        raise SystemExit(f"error: {output} exists; pass a new folder (nothing is overwritten)")
    if args.scenes < 1:
        parser.error("--scenes must be at least 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    model = ViTAStereoModel.from_pretrained(args.model).eval()
    if not hasattr(model.backend, "reset_refinement"):
        raise UsageError(f"{args.model}: the {model.config.backend} back end has no refinement to reset")
    processor = ViTAStereoImageProcessor.for_model(model.config)
    model.backend.reset_refinement()
    records = synthetic_records(
        None, "train", args.scenes, args.height, args.width, args.max_disparity, scene_mix="kinds"
    )

    def batches():
        for record in tqdm(records, desc="BatchNorm statistics", unit="scene"):
            scene = render_synthetic_record(record["synthetic_scene"])
            inputs = processor(scene.left, scene.right, return_tensors="pt")
            yield {key: inputs[key] for key in ("pixel_values_left", "pixel_values_right")}

    calibrate_batch_norm(model, model.backend.cnet, batches())
    model.save_pretrained(output)
    processor.save_pretrained(output)
    print(f"saved {output}: fresh refinement, context BatchNorms measured on {args.scenes} training scenes")


if __name__ == "__main__":
    main()
