#!/usr/bin/env python
r"""
Why an IGEV-backed ViTAStereo's refinement does (or does not) refine: the measurements of docs/training.md's
"Does the refinement learn?".

For each model given, on synthetic scenes of the `kinds` mix (`--split eval`: the held-out split; `--split train`:
the training distribution, seeds a run trains on):

1. **Per-iteration error**: EPE and bad-1 / bad-2 over all pixels and on thin-structure pixels, for the initial
   estimate (the geometry volume's soft-argmin, upsampled by its own superpixel weights) and after each GRU update,
   and the mean |change| each update makes.
2. **The upsampling, and the 1/4 map apart from it**: the final 1/4-scale disparity upsampled by the learned convex
   weights against plain bilinear and nearest upsampling of the same map: whether the upsampling learned anything
   beyond bilinear. Since the initial estimate and the updates are upsampled by different weights (the initial
   estimate's from the features, each update's from the GRU state), every 1/4 map is also upsampled by the initial
   estimate's weights, and compared with the area-averaged truth at 1/4 scale (in 1/4-scale pixels; 4x4 windows
   fully known): whether the recurrence moves the 1/4 map toward the truth, whatever its upsampling does. The
   truth's own 1/4 map, upsampled both ways, bounds what any 1/4 map can reach. And per scene, the initial and the
   final error: where the updates help and where they do not.
3. **The context network and the gates**: how saturated the GRU's initial hidden state is (share of |tanh| > 0.99),
   the share of each GRU's update-gate units that are not saturated (z in (0.05, 0.95)), the mean magnitudes of the
   gate's two pre-activation terms (from the state and inputs, from the context network's biases), and the
   statistics of every BatchNorm (running statistics still at their initial 0 / 1, i.e. never updated).
4. **What the lookup offers**: on the 1/4 cells whose initial estimate is off by more than 1 and at most the lookup
   radius (in 1/4-scale pixels, against the area-averaged truth), so that the truth lies inside the window every GRU
   step reads, the candidate each of the lookup's two sources would pick in that window (the largest all-pairs
   correlation of the matching features, the geometry volume's most likely disparity) and the 1/4 map the updates
   end on (`working_disparity`): how often each lies more than half a 1/4-scale pixel nearer the truth than the
   start, or farther. Evidence for the truth that the updates do not follow is a refinement that did not learn to
   read it, not one that had nothing to read.
5. **Gradients** (`--gradient-steps N`): N training-mode forward / backward passes of the released loss on training
   scenes at `--crop` with the paper's freeze (as `examples/finetune_kitti.py` does by default), the gradient norm of
   each part of the model, and the gradient each loss term (the initial estimate's, each iteration's) sends to the
   update block and to the context network.

    python benchmarks/diagnose_refinement.py --model models/vitastereo-small-synthetic --scenes 10 \
        --height 224 --width 512 --max-disparity 112 --gradient-steps 4 --output diagnosis.json

Float32, the given number of iterations (default: the model's evaluation count); the scenes are rendered by the
library's generator, never an evaluation pair.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from unittest import mock

import torch
import torch.nn.functional as F

from vitas_hf import ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.backends.igev import igev
from vitas_hf.backends.igev.cost_volume import all_pairs_row_correlation, context_upsample, disparity_regression
from vitas_hf.backends.igev.update import recording_update_gates
from vitas_hf.data.synthetic import render_synthetic_record, synthetic_records
from vitas_hf.losses import config_loss_options, sequence_loss_terms
from vitas_hf.training import at_initial_statistics, batch_norms_of

PARTS = {
    "backbone": ("backbone.",),
    "adapter": ("adapter.",),
    "cost volume": (
        "backend.stem_2.",
        "backend.stem_4.",
        "backend.conv.",
        "backend.desc.",
        "backend.corr_",
        "backend.cost_agg.",
        "backend.classifier.",
    ),
    "initial upsampling": ("backend.spx.", "backend.spx_2.", "backend.spx_4."),
    "context network": ("backend.cnet.", "backend.context_zqr_convs."),
    "update block": ("backend.update_block.gru", "backend.update_block.encoder.", "backend.update_block.disp_head."),
    "upsampling mask": ("backend.update_block.mask_feat_4.", "backend.spx_gru.", "backend.spx_2_gru."),
}
"""The parts of an IGEV-backed model whose gradients are reported, by parameter-name prefix."""


def part_of(name: str) -> str:
    """The [`PARTS`] entry a parameter belongs to ("other" if none)."""
    return next((part for part, prefixes in PARTS.items() if name.startswith(prefixes)), "other")


def error_rates(errors: list[torch.Tensor]) -> dict[str, float]:
    """EPE, bad-1 and bad-2 (%) over the pixels of every error map in `errors` (absolute errors, known pixels)."""
    error = torch.cat(errors)
    if error.numel() == 0:
        return {"epe": float("nan"), "bad1": float("nan"), "bad2": float("nan")}
    return {
        "epe": error.mean().item(),
        "bad1": 100 * (error > 1).float().mean().item(),
        "bad2": 100 * (error > 2).float().mean().item(),
    }


def scenes_of(split: str, count: int, height: int, width: int, max_disparity: float) -> list:
    """The first `count` rendered scenes of `split` of the `kinds` mix."""
    records = synthetic_records(None, split, count, height, width, max_disparity, scene_mix="kinds")
    return [render_synthetic_record(record["synthetic_scene"]) for record in records]


def as_inputs(processor: ViTAStereoImageProcessor, scene) -> dict[str, torch.Tensor]:
    inputs = dict(processor(scene.left, scene.right, return_tensors="pt"))
    return {key: value for key, value in inputs.items() if key.startswith("pixel_values")}


def cropped(disparity: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A padded map cut back to the scene's (H, W): the processor pads at the bottom and the right."""
    return disparity[..., : size[0], : size[1]]


@torch.no_grad()
def iteration_errors(model: ViTAStereoModel, scenes: list, num_iterations: int) -> dict:
    """Per-iteration errors, the upsampling comparison, the hidden state's saturation and the GRUs' gates over
    `scenes`."""
    processor = ViTAStereoImageProcessor.for_model(model.config)
    backend = model.backend
    quarter_maps: list[torch.Tensor] = []  # the start and each update's 1/4 map, in full-resolution pixels
    initial_weights: list[torch.Tensor] = []
    upsample, initial_upsampling_weights = backend.upsample_disparity, backend.initial_upsampling_weights
    encoder_forward = backend.update_block.encoder.forward

    def recording_upsample(disparity, mask_features, stem_2x):  # keeps the 1/4-scale map each update upsamples
        quarter_maps.append(disparity.detach() * 4.0)
        return upsample(disparity, mask_features, stem_2x)

    def recording_encoder(disparity, geometry):  # its first call of a pass sees the start of the recurrence
        if not quarter_maps:
            quarter_maps.append(disparity.detach().float() * 4.0)
        return encoder_forward(disparity, geometry)

    def recording_initial_weights(features_left_4, stem_2x):
        initial_weights.append(initial_upsampling_weights(features_left_4, stem_2x))
        return initial_weights[-1]

    saturation = []
    context_forward = backend.cnet.forward

    def recording_context(image):
        outputs = context_forward(image)
        saturation.append([(torch.tanh(hidden).abs() > 0.99).float().mean().item() for hidden, _ in outputs])
        return outputs

    backend.upsample_disparity, backend.cnet.forward = recording_upsample, recording_context
    backend.initial_upsampling_weights, backend.update_block.encoder.forward = (
        recording_initial_weights,
        recording_encoder,
    )
    errors: dict[tuple, list[torch.Tensor]] = defaultdict(list)
    quarter_errors: dict[str, list[torch.Tensor]] = defaultdict(list)
    per_scene: list[dict] = []
    changes = defaultdict(list)
    try:
        with recording_update_gates(backend.update_block) as gate_records:
            for scene in scenes:
                quarter_maps.clear()
                initial_weights.clear()
                output = model(
                    **as_inputs(processor, scene), num_iterations=num_iterations, output_disparity_predictions=True
                )
                target = torch.from_numpy(scene.disparity)
                size = target.shape
                regions = {"all": target > 0, "thin": torch.from_numpy(scene.thin_structure) & (target > 0)}
                maps = {"initial": cropped(output.initial_disparity[0], size)}
                for i, prediction in enumerate(output.disparity_predictions):
                    maps[f"update {i + 1}"] = cropped(prediction[0], size)
                    previous = maps["initial"] if i == 0 else maps[f"update {i}"]
                    changes[f"update {i + 1}"].append((maps[f"update {i + 1}"] - previous).abs().mean().item())
                final_quarter = quarter_maps[-1]
                maps["last update, bilinear upsampling"] = cropped(bilinear_by_4(final_quarter), size)
                nearest = F.interpolate(final_quarter, scale_factor=4, mode="nearest")[0, 0]
                maps["last update, nearest upsampling"] = cropped(nearest, size)
                truth, known = quarter_truth(target, final_quarter.shape[-2:])
                for step, quarter in enumerate(quarter_maps):
                    if step & (step - 1) and step != len(quarter_maps) - 1:
                        continue  # the start, the powers of 2 and the last
                    name = "initial" if step == 0 else f"update {step}"
                    maps[f"{name}, initial weights"] = cropped(context_upsample(quarter, initial_weights[0])[0], size)
                    quarter_errors[name].append((quarter[0, 0] - truth)[known].abs() / 4.0)
                maps["true 1/4 map, initial weights"] = cropped(
                    context_upsample(truth[None, None], initial_weights[0])[0], size
                )
                maps["true 1/4 map, bilinear upsampling"] = cropped(bilinear_by_4(truth[None, None]), size)
                for name, prediction in maps.items():
                    for region, mask in regions.items():
                        errors[(name, region)].append((prediction - target).abs()[mask])
                last = f"update {len(output.disparity_predictions)}"
                per_scene.append(
                    {"kind": scene.kind}
                    | {name: error_rates([(maps[name] - target).abs()[regions["all"]]]) for name in ("initial", last)}
                )
    finally:  # back to the classes' methods
        del backend.upsample_disparity, backend.cnet.forward, backend.initial_upsampling_weights
        del backend.update_block.encoder.forward

    return {
        "errors": {f"{name} / {region}": error_rates(maps) for (name, region), maps in errors.items()},
        "quarter_map_errors": {name: error_rates(maps) for name, maps in quarter_errors.items()},
        "per_scene": per_scene,
        "mean_change": {name: sum(values) / len(values) for name, values in changes.items()},
        "hidden_saturation_per_level": [sum(level) / len(saturation) for level in zip(*saturation, strict=True)],
        "update_gates": {
            name: {key: sum(call[key] for call in calls) / len(calls) for key in calls[0]}
            for name, calls in gate_records.items()
        },
    }


def best_in_window(scores: torch.Tensor, candidates: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """(h, w, K) `scores` of the (h, w, K) `candidates` disparities -> (h, w) float, the candidate of the highest score
    among the `allowed` ones."""
    best = scores.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
    return candidates.gather(-1, best)[..., 0].float()


@torch.no_grad()
def lookup_evidence(model: ViTAStereoModel, scenes: list, num_iterations: int) -> dict:
    """Part 4: over the cells whose start is off by (1, radius] 1/4-scale pixels, the share (%) where the
    correlation's, the geometry volume's and the updates' answer lies more than 0.5 nearer to the truth than the
    start or farther, and the mean error of each there."""
    processor = ViTAStereoImageProcessor.for_model(model.config)
    radius = model.backend.radius
    captured = {}

    def recording_lookup(left, right, geometry_volume, *args):
        captured["left"], captured["right"] = left[:1].float(), right[:1].float()
        return volume_class(left, right, geometry_volume, *args)

    def recording_regression(probabilities):
        captured["probabilities"] = probabilities[0]
        return disparity_regression(probabilities)

    volume_class = igev.CombinedGeoEncodingVolume
    sums = defaultdict(float)
    with (
        mock.patch.object(igev, "CombinedGeoEncodingVolume", recording_lookup),
        mock.patch.object(igev, "disparity_regression", recording_regression),
    ):
        for scene in scenes:
            output = model(**as_inputs(processor, scene), num_iterations=num_iterations)
            probabilities = captured["probabilities"].float()  # (D, h, w)
            start = disparity_regression(probabilities[None])[0, 0]
            truth, known = quarter_truth(torch.from_numpy(scene.disparity), start.shape)
            truth = truth / 4.0  # in 1/4-scale pixels
            error = (start - truth).abs()
            cells = known & (error > 1) & (error <= radius)
            width = start.shape[-1]
            candidates = start.round().long()[..., None] + torch.arange(-radius, radius + 1)  # (h, w, K)
            matched = torch.arange(width).view(1, width, 1) - candidates  # the right view's columns
            inside = (candidates >= 0) & (matched >= 0)
            correlation = all_pairs_row_correlation(captured["left"], captured["right"])[0]  # (h, w, w)
            answers = {
                "correlation": best_in_window(correlation.gather(2, matched.clamp(0, width - 1)), candidates, inside),
                "geometry volume": best_in_window(
                    probabilities.permute(1, 2, 0).gather(2, candidates.clamp(0, len(probabilities) - 1)),
                    candidates,
                    inside & (candidates < len(probabilities)),
                ),
                "after the updates": output.working_disparity[0],
            }
            sums["cells"] += cells.sum().item()
            sums["start error"] += error[cells].sum().item()
            for name, answer in answers.items():
                moved = (answer - truth).abs()
                sums[f"{name} nearer"] += (cells & (moved < error - 0.5)).sum().item()
                sums[f"{name} farther"] += (cells & (moved > error + 0.5)).sum().item()
                sums[f"{name} error"] += moved[cells].sum().item()
    count = max(sums["cells"], 1)
    return {
        "cells": int(sums["cells"]),
        "start error": sums["start error"] / count,
        **{
            name: {
                "nearer": 100 * sums[f"{name} nearer"] / count,
                "farther": 100 * sums[f"{name} farther"] / count,
                "error": sums[f"{name} error"] / count,
            }
            for name in ("correlation", "geometry volume", "after the updates")
        },
    }


def bilinear_by_4(quarter: torch.Tensor) -> torch.Tensor:
    """(1, 1, h, w) -> (4h, 4w), bilinear."""
    return F.interpolate(quarter, scale_factor=4, mode="bilinear", align_corners=False)[0, 0]


def quarter_truth(target: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """
    (H, W) ground truth (0 unknown) -> its (h, w) = `size` map at 1/4 scale, each pixel the mean of the known truth
    in its 4x4 window (the processor's padding, at the bottom and the right, unknown), and where all 16 are known.
    """
    padded = target.new_zeros(1, 1, 4 * size[0], 4 * size[1])
    padded[0, 0, : target.shape[0], : target.shape[1]] = target
    known = (padded > 0).float()
    share = F.avg_pool2d(known, 4)
    mean = F.avg_pool2d(padded * known, 4) / share.clamp_min(1e-6)
    return mean[0, 0], share[0, 0] == 1


def batch_norm_statistics(model: ViTAStereoModel) -> dict:
    """How many BatchNorms the model has and how many still hold their initial running statistics."""
    norms = batch_norms_of(model)
    return {"batch_norms": len(norms), "at_initial_statistics": sum(map(at_initial_statistics, norms))}


def loss_terms(model: ViTAStereoModel, output, labels: torch.Tensor) -> dict[str, torch.Tensor]:
    """The terms of the model's sequence loss one by one, by name: the initial estimate's, then each update's."""
    config = model.config
    terms = sequence_loss_terms(
        output.initial_disparity,
        output.disparity_predictions,
        labels,
        max_disparity=config.max_disparity,
        gamma=config.loss_gamma,
        **config_loss_options(config),
    )
    names = ["initial estimate"] + [f"update {i + 1}" for i in range(len(terms) - 1)]
    return dict(zip(names, terms, strict=True))


def gradient_norms(model: ViTAStereoModel, scenes: list, crop_size: tuple[int, int]) -> dict:
    """Per part of the model: the gradient norm of the released loss, and of each of its terms for two parts."""
    processor = ViTAStereoImageProcessor.for_model(model.config)
    model.freeze_backbone()
    model.freeze_batch_norm()
    model.train()
    params = {name: p for name, p in model.named_parameters() if p.requires_grad}
    watched = {
        part: [p for name, p in params.items() if part_of(name) == part]
        for part in ("update block", "context network", "upsampling mask", "cost volume")
    }
    per_part = defaultdict(list)
    per_term = defaultdict(list)
    for scene in scenes:
        height, width = crop_size
        left = torch.from_numpy(scene.left[:height, :width].copy())
        right = torch.from_numpy(scene.right[:height, :width].copy())
        target = torch.from_numpy(scene.disparity[:height, :width].copy())
        inputs = dict(processor.pad([left.permute(2, 0, 1)], [right.permute(2, 0, 1)], labels=[target]))
        labels = inputs.pop("labels")
        inputs = {key: value for key, value in inputs.items() if key.startswith("pixel_values")}
        output = model(**inputs, labels=labels)
        terms = loss_terms(model, output, labels)
        check = sum(terms.values())
        if not torch.allclose(check, output.loss, rtol=1e-4):
            raise RuntimeError(f"the loss terms add up to {check.item()}, the model's loss is {output.loss.item()}")
        model.zero_grad(set_to_none=True)
        output.loss.backward(retain_graph=True)
        for part in PARTS:
            grads = [p.grad for name, p in params.items() if part_of(name) == part and p.grad is not None]
            if grads:
                per_part[part].append(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])).item())
        tensors = [p for part_tensors in watched.values() for p in part_tensors]
        for term, loss in terms.items():
            grads = iter(torch.autograd.grad(loss, tensors, retain_graph=True, allow_unused=True))
            for part, part_tensors in watched.items():
                norms = [g.norm() for g in (next(grads) for _ in part_tensors) if g is not None]
                per_term[(term, part)].append(torch.linalg.vector_norm(torch.stack(norms)).item() if norms else 0.0)
    model.eval()
    return {
        "per_part": {part: sum(v) / len(v) for part, v in per_part.items()},
        "per_term": {f"{term} -> {part}": sum(v) / len(v) for (term, part), v in per_term.items()},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", required=True, help="model folders (save_pretrained), IGEV back end")
    parser.add_argument("--scenes", type=int, default=10, help="scenes of the split (5 kinds, interleaved)")
    parser.add_argument("--split", choices=("eval", "train"), default="eval")
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=112.0)
    parser.add_argument("--num-iterations", type=int, help="default: each model's config.eval_iterations")
    parser.add_argument("--gradient-steps", type=int, default=0, help="training scenes for the gradient study")
    parser.add_argument("--crop", type=int, nargs=2, default=(160, 384), metavar=("H", "W"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", help="write the results as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    scenes = scenes_of(args.split, args.scenes, args.height, args.width, args.max_disparity)
    training_scenes = scenes_of("train", args.gradient_steps, args.height, args.width, args.max_disparity)
    results = {}
    for folder in args.model:
        model = ViTAStereoModel.from_pretrained(folder).eval()
        if model.config.backend != "igev":
            parser.error(f"{folder}: the diagnosis reads the IGEV back end's modules, not {model.config.backend!r}")
        iterations = args.num_iterations or model.config.eval_iterations
        result = {"batch_norm": batch_norm_statistics(model)}
        result |= iteration_errors(model, scenes, iterations)
        result["lookup_evidence"] = lookup_evidence(model, scenes, iterations)
        if training_scenes:
            result["gradients"] = gradient_norms(model, training_scenes, tuple(args.crop))
        results[folder] = result
        print(f"\n{folder} ({args.split} split, {len(scenes)} scenes, {iterations} iterations)")
        print(f"  BatchNorms at their initial statistics: {result['batch_norm']}")
        print(f"  hidden-state saturation per GRU level: {result['hidden_saturation_per_level']}")
        for name, gate in result["update_gates"].items():
            print(
                f"  {name} update gate: {100 * gate['open']:.1f}% of units not saturated; mean |pre-activation| from "
                f"the state and inputs {gate['own']:.3f}, from the context biases {gate['context']:.3f}"
            )
        print(f"  {'':40s} {'EPE':>7s} {'bad-1':>7s} {'bad-2':>7s} {'thin EPE':>9s} {'|change|':>9s}")
        for name in [key[: -len(" / all")] for key in result["errors"] if key.endswith(" / all")]:
            row, thin = result["errors"][f"{name} / all"], result["errors"][f"{name} / thin"]
            change = result["mean_change"].get(name)
            print(
                f"  {name:40s} {row['epe']:7.3f} {row['bad1']:7.2f} {row['bad2']:7.2f} {thin['epe']:9.3f}"
                + (f" {change:9.3f}" if change is not None else "")
            )
        print(
            f"  the 1/4 map against the area-averaged truth, in 1/4-scale pixels {'EPE':>7s} {'bad-1':>7s} {'bad-2':>7s}"
        )
        for name, row in result["quarter_map_errors"].items():
            print(f"  {name:64s} {row['epe']:7.3f} {row['bad1']:7.2f} {row['bad2']:7.2f}")
        evidence = result["lookup_evidence"]
        print(
            f"  the {evidence['cells']} 1/4 cells whose start is off by (1, {model.backend.radius}] 1/4-scale pixels "
            f"(mean {evidence['start error']:.3f}): nearer the truth / farther (%), mean error"
        )
        for name in ("correlation", "geometry volume", "after the updates"):
            row = evidence[name]
            print(f"    {name:20s} {row['nearer']:6.1f} / {row['farther']:5.1f}  {row['error']:.3f}")
        print("  per scene, EPE / bad-1 all pixels: initial -> last update")
        for row in result["per_scene"]:
            start, end = (row[key] for key in row if key != "kind")
            print(
                f"    {row['kind']:12s} {start['epe']:7.3f} / {start['bad1']:6.2f} -> {end['epe']:7.3f} / {end['bad1']:6.2f}"
            )
        if training_scenes:
            print("  gradient norm per part:", json.dumps(result["gradients"]["per_part"], indent=None))
            for key, value in result["gradients"]["per_term"].items():
                print(f"    {key:50s} {value:.4g}")
    if args.output:
        with open(args.output, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
