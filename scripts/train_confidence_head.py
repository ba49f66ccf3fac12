#!/usr/bin/env python
r"""
Fits the learned confidence ([`vitas_hf.backends.confidence_head.ConfidenceHead`]) of an IGEV-backed ViTAStereo and
writes it into the model folder: the model runs on synthetic training scenes (the `kinds` mix's `train` split, never
an evaluation scene), the head's inputs ([`confidence_features`]) are recorded with each pixel's true error, and
the head learns the probability that the error is below `CORRECT_THRESHOLD` (2 px; binary cross-entropy, Adam). Its
weights are added to `model.safetensors` (every other tensor stays as it was) and `config.json` gets
`igev_confidence_head: true`. The head reads the final disparity, so refit it whenever the refinement changes:

    python scripts/train_confidence_head.py --model models/vitastereo-small-synthetic \
        --scenes 40 --height 224 --width 512 --max-disparity 112 --threads 2

A folder that already has a head is refused unless `--overwrite` is given. On a 2-core CPU shared with other work
(2026-12-24, one thread) recording the 40 scenes took 4.5 minutes and the 1,200 steps 1.5 minutes under a light
load (600 steps took up to 9 minutes under a heavy one).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.backends.confidence_head import CORRECT_THRESHOLD, ConfidenceHead
from vitas_hf.data.io import write_atomically
from vitas_hf.data.synthetic import render_synthetic_record, synthetic_records
from vitas_hf.errors import UsageError

HEAD_PREFIX = "backend.confidence_head."
"""Where the head's weights sit in the model's state dict."""


def record_features(
    model: ViTAStereoModel, processor: ViTAStereoImageProcessor, records: list[dict]
) -> tuple[torch.Tensor, torch.Tensor]:
    """
    Runs `model` (with a confidence head, whose inputs are caught on their way in) on each synthetic record.

    Returns:
        (N, C, H, W) float32 features and (N, H, W) float32 errors of the final disparity in pixels, NaN where there
        is no ground truth.
    """
    caught = []
    hook = model.backend.confidence_head.register_forward_pre_hook(lambda module, args: caught.append(args[0]))
    features, errors = [], []
    try:
        for record in tqdm(records, desc="confidence features", unit="scene"):
            scene = render_synthetic_record(record["synthetic_scene"])
            inputs = processor(scene.left, scene.right, return_tensors="pt")
            height, width = inputs["resized_sizes"][0].tolist()
            if (height, width) != scene.disparity.shape:
                raise UsageError(f"the scenes ({scene.disparity.shape}) must not be resized by the image processor")
            with torch.no_grad():
                output = model(inputs["pixel_values_left"], inputs["pixel_values_right"], output_confidence=True)
            target = torch.from_numpy(scene.disparity)
            error = (output.predicted_disparity[0, :height, :width] - target).abs()
            features.append(caught.pop()[0, :, :height, :width].float())
            errors.append(torch.where(target > 0, error, torch.nan))
    finally:
        hook.remove()
    return torch.stack(features), torch.stack(errors)


def fit_head(
    head: ConfidenceHead,
    features: torch.Tensor,
    errors: torch.Tensor,
    steps: int,
    crop: int = 96,
    batch_size: int = 8,
    learning_rate: float = 3e-3,
) -> float:
    """
    Trains `head` in place on random `crop` x `crop` windows (at most the scenes' size) of the recorded scenes ((N, C, H, W) `features`,
    (N, H, W) `errors`, NaN where unknown): binary cross-entropy of "error below `CORRECT_THRESHOLD`" over the pixels
    with ground truth; Adam, the rate decayed by cosine to 0. Returns the last 50 steps' mean loss.
    """
    targets = torch.where(errors.isnan(), -1.0, (errors < CORRECT_THRESHOLD).float())
    optimizer = torch.optim.Adam(head.parameters(), lr=learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    num_scenes, _, height, width = features.shape
    crop = min(crop, height, width)
    losses = []
    head.train()
    for _ in tqdm(range(steps), desc="fitting the head", unit="step"):
        scenes = torch.randint(num_scenes, (batch_size,))
        tops = torch.randint(height - crop + 1, (batch_size,))
        lefts = torch.randint(width - crop + 1, (batch_size,))
        windows = [
            (scene, slice(top, top + crop), slice(left, left + crop))
            for scene, top, left in zip(scenes, tops, lefts, strict=True)
        ]
        batch = torch.stack([features[scene, :, rows, columns] for scene, rows, columns in windows])
        target = torch.stack([targets[scene, rows, columns] for scene, rows, columns in windows])
        known = target >= 0
        loss = F.binary_cross_entropy_with_logits(head.logits(batch)[known], target[known])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
    head.eval()
    return sum(losses[-50:]) / len(losses[-50:])


def write_head(folder: Path, head: ConfidenceHead) -> None:
    """Adds `head`'s weights to `folder/model.safetensors` (in the dtype of the file's weights; the other tensors
    untouched) and sets `igev_confidence_head` in `folder/config.json`."""
    weights = {
        key: value for key, value in load_file(folder / "model.safetensors").items() if not key.startswith(HEAD_PREFIX)
    }
    dtype = next(value.dtype for value in weights.values() if value.is_floating_point())  # not a BatchNorm count's
    weights |= {HEAD_PREFIX + key: value.detach().to(dtype).contiguous() for key, value in head.state_dict().items()}
    mode = (folder / "model.safetensors").stat().st_mode
    write_atomically(folder / "model.safetensors", lambda path: save_file(weights, path, metadata={"format": "pt"}))
    (folder / "model.safetensors").chmod(mode)
    config = json.loads((folder / "config.json").read_text())
    config["igev_confidence_head"] = True
    write_atomically(
        folder / "config.json", lambda path: path.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--model", required=True, help="an IGEV-backed model folder (save_pretrained); written in place"
    )
    parser.add_argument("--scenes", type=int, default=40, help="synthetic training scenes")
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--steps", type=int, default=1200, help="optimiser steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--overwrite", action="store_true", help="replace the head the folder already has")
    args = parser.parse_args(argv)
    folder = Path(args.model)
    if args.scenes < 1 or args.steps < 1:
        parser.error("--scenes and --steps must be at least 1")
    if not (folder / "model.safetensors").is_file():
        raise SystemExit(f"error: {folder} has no model.safetensors (a save_pretrained folder is needed)")
    if json.loads((folder / "config.json").read_text()).get("igev_confidence_head") and not args.overwrite:
        raise SystemExit(f"error: {folder} already has a confidence head; pass --overwrite to replace it")
    torch.set_num_threads(args.threads)

    model = ViTAStereoModel.from_pretrained(folder, igev_confidence_head=True).eval()
    if model.config.backend != "igev":
        raise UsageError(f"{folder}: the learned confidence is for the IGEV back end, not {model.config.backend}")
    processor = ViTAStereoImageProcessor.for_model(model.config)
    records = synthetic_records(
        None, "train", args.scenes, args.height, args.width, args.max_disparity, scene_mix="kinds"
    )
    features, errors = record_features(model, processor, records)
    torch.manual_seed(args.seed)  # the head's weights and windows depend on the seed only
    head = ConfidenceHead()
    loss = fit_head(head, features, errors, args.steps)
    write_head(folder, head)
    correct = (errors[~errors.isnan()] < CORRECT_THRESHOLD).double().mean()
    print(
        f"wrote the confidence head into {folder}: {args.scenes} training scenes, {args.steps} steps, final loss "
        f"{loss:.4f} ({100 * correct:.1f}% of pixels within {CORRECT_THRESHOLD:g} px)"
    )


if __name__ == "__main__":
    main()
