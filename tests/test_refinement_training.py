"""Training teaches the IGEV back end's refinement: after a short run from random weights, on the library's synthetic
scenes, with the training script's defaults (scaled down to 16 scenes of 64 x 128 without augmentation, so that
150 steps learn something), the GRU updates make the disparity better, not worse (docs/training.md, "Does the
refinement learn?"). With the library's earlier initialisation (Kaiming everywhere, the GRUs' gates saturated from
the start) the same run's updates made bad-1 worse."""

from __future__ import annotations

import pytest
import torch
from huggingface_hub.errors import StrictDataclassClassValidationError

from tests.helpers import random_pair, tiny_config
from tests.helpers.training import FINETUNE, run
from vitas_hf import ViTAStereoConfig, ViTAStereoImageProcessor, ViTAStereoModel
from vitas_hf.backends.igev.igev import perturbed_start
from vitas_hf.backends.igev.update import recording_update_gates
from vitas_hf.data.synthetic import render_synthetic_record, synthetic_records
from vitas_hf.shipped_model import SHIPPED_MODEL
from vitas_hf.training import at_initial_statistics, batch_norms_of, calibrate_batch_norm

HEIGHT, WIDTH, MAX_DISPARITY = 64, 128, 24
TRAIN_ITERATIONS = 4


def per_update_errors(model: ViTAStereoModel, scenes: list) -> list[torch.Tensor]:
    """For the initial estimate and each of `TRAIN_ITERATIONS` updates: |error| at every known pixel of `scenes`."""
    processor = ViTAStereoImageProcessor.for_model(model.config)
    errors = []
    with torch.no_grad():
        for scene in scenes:
            inputs = processor(scene.left, scene.right, return_tensors="pt")
            output = model(
                inputs["pixel_values_left"],
                inputs["pixel_values_right"],
                num_iterations=TRAIN_ITERATIONS,
                output_disparity_predictions=True,
            )
            target = torch.from_numpy(scene.disparity)
            known = target > 0
            maps = (output.initial_disparity, *output.disparity_predictions)
            errors.append([(prediction[0, :HEIGHT, :WIDTH] - target).abs()[known] for prediction in maps])
    return [torch.cat(step) for step in zip(*errors, strict=True)]


@pytest.mark.slow
def test_a_short_run_from_random_weights_teaches_the_updates_to_refine(tmp_path):
    config = tiny_config(max_disparity=32, train_iterations=TRAIN_ITERATIONS, eval_iterations=TRAIN_ITERATIONS)
    config.save_pretrained(tmp_path / "config")
    run(
        FINETUNE,
        *("--config_name", str(tmp_path / "config"), "--dataset", "synthetic", "--synthetic_scene_mix", "kinds"),
        *("--synthetic_size", str(HEIGHT), str(WIDTH), "--synthetic_max_disparity", str(MAX_DISPARITY)),
        *("--synthetic_num_samples", "16", "--crop_size", str(HEIGHT), str(WIDTH), "--no_augmentation"),
        *("--per_device_train_batch_size", "2", "--max_steps", "150", "--learning_rate", "5e-4"),
        *("--eval_steps", "0", "--report_to", "none", "--seed", "0"),
        *("--output_dir", str(tmp_path / "run")),
    )
    model = ViTAStereoModel.from_pretrained(tmp_path / "run" / "final").eval()
    records = synthetic_records(None, "eval", 6, HEIGHT, WIDTH, MAX_DISPARITY, scene_mix="kinds")
    errors = per_update_errors(model, [render_synthetic_record(record["synthetic_scene"]) for record in records])
    epe = [error.mean().item() for error in errors]
    bad_1 = [100 * (error > 1).float().mean().item() for error in errors]
    # index 1: after the first update; -1: after the last one of the count it trained with. The library's earlier
    # initialisation failed both (the updates after the first made it worse); 150 steps of a tiny model do not reach
    # the shipped model's margin, so the bar is that the later updates improve at all
    assert bad_1[-1] < bad_1[1], f"bad-1 per update (initial first): {bad_1}"
    assert epe[-1] < epe[1], f"EPE per update (initial first): {epe}"


def open_update_gates(model: ViTAStereoModel, left: torch.Tensor, right: torch.Tensor) -> dict[str, float]:
    """Per ConvGRU of the IGEV update block, the mean share of update-gate units in (0.05, 0.95) over one pass."""
    with recording_update_gates(model.backend.update_block) as records, torch.no_grad():
        model(left, right, num_iterations=2)
    return {name: sum(call["open"] for call in calls) / len(calls) for name, calls in records.items()}


@pytest.mark.parametrize("config", ["tiny", "shipped architecture"])
def test_a_randomly_initialised_model_starts_with_gru_gates_that_can_learn(config):
    # the library's earlier initialisation (Kaiming everywhere) left 9-12% (tiny) and 14-19% (shipped architecture)
    # of the 1/4 GRU's update-gate units unsaturated at random init; the released one leaves 29-35% and 54-80%
    torch.manual_seed(0)
    if config == "tiny":
        model = ViTAStereoModel(tiny_config()).eval()
    else:
        model = ViTAStereoModel(ViTAStereoConfig.from_pretrained(SHIPPED_MODEL)).eval()
    left, right = random_pair(height=128, width=256)
    shares = open_update_gates(model, left, right)
    assert shares["gru04"] > 0.25, shares  # the 1/4 GRU, whose state gives the update


def test_calibrating_measures_the_statistics_of_that_part_only():
    model = tiny_model_with_backend_batch_norm()
    left, right = random_pair(height=64, width=128)
    before = {name: buffer.clone() for name, buffer in model.named_buffers()}
    pairs = calibrate_batch_norm(
        model, model.backend.cnet, iter([{"pixel_values_left": left, "pixel_values_right": right}])
    )
    assert pairs == 1 and not model.training
    context_norms = batch_norms_of(model.backend.cnet)
    assert context_norms and not any(at_initial_statistics(norm) for norm in context_norms)
    assert all(norm.momentum == 0.1 for norm in context_norms)  # restored
    changed = {name for name, buffer in model.named_buffers() if not torch.equal(buffer, before[name])}
    assert changed and all(name.startswith("backend.cnet.") for name in changed)
    with pytest.raises(ValueError, match="has no BatchNorm"):
        calibrate_batch_norm(model, model.backend.update_block, iter([]))


def tiny_model_with_backend_batch_norm() -> ViTAStereoModel:
    torch.manual_seed(0)
    return ViTAStereoModel(tiny_config()).eval()


def test_a_fresh_refinement_keeps_the_initial_estimate_and_trains_alone():
    model = tiny_model_with_backend_batch_norm()
    left, right = random_pair(height=64, width=128)
    with torch.no_grad():
        before = model(left, right, num_iterations=2, output_disparity_predictions=True)
    update_weight = model.backend.update_block.gru04.convq.weight.clone()
    model.backend.reset_refinement()
    updates = []
    model.backend.update_block.disp_head.register_forward_hook(lambda module, inputs, output: updates.append(output))
    with torch.no_grad():
        after = model(left, right, num_iterations=2, output_disparity_predictions=True)
    torch.testing.assert_close(after.initial_disparity, before.initial_disparity, rtol=0, atol=0)
    assert len(updates) == 2 and all(not update.any() for update in updates)  # starts from the initial estimate
    assert not torch.equal(model.backend.update_block.gru04.convq.weight, update_weight)
    assert not torch.equal(after.predicted_disparity, before.predicted_disparity)

    model.freeze_initial_estimate()
    trainable = {name for name, parameter in model.named_parameters() if parameter.requires_grad}
    refinement = tuple(f"backend.{name}." for name in model.backend.refinement_modules())
    assert trainable and all(name.startswith(refinement) for name in trainable)
    assert any(name.startswith("backend.cnet.") for name in trainable)
    assert not any(name.startswith(("backbone.", "adapter.", "backend.cost_agg.")) for name in trainable)


def test_a_perturbed_start_is_smooth_non_negative_and_leaves_about_half_the_pairs_alone():
    torch.manual_seed(0)
    disparity = torch.full((64, 1, 40, 96), 30.0)
    perturbed = perturbed_start(disparity, 2.0)
    offsets = (perturbed - disparity).flatten(1)
    moved = offsets.abs().amax(dim=1) > 0
    assert 16 < moved.sum() < 48  # each pair with probability 1/2
    spread = offsets[moved].std(dim=1)
    assert ((spread > 0.8) & (spread < 2.2)).all()  # the grid's std 2, smoothed by the bilinear upsampling
    steps = (perturbed[moved][..., 1:] - perturbed[moved][..., :-1]).abs().mean()
    assert steps < 0.4 * spread.mean()  # smooth: independent noise would step about 1.1x its spread
    assert (perturbed_start(torch.zeros(8, 1, 5, 7), 10.0) >= 0).all()


def refinement_starts(model: ViTAStereoModel, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """The disparity the first update of one pass starts from, (B, 1, h, w)."""
    starts = []
    handle = model.backend.update_block.encoder.register_forward_hook(
        lambda module, inputs, output: starts.append(inputs[0].detach())
    )
    try:
        model(left, right, num_iterations=1, output_disparity_predictions=True)
    finally:
        handle.remove()
    return starts[0]


def released_and_with(**option) -> tuple[ViTAStereoModel, ViTAStereoModel, torch.Tensor, torch.Tensor]:
    """A tiny released model, the same weights with a training-only `option`, and a batch of 8 pairs; checks that
    inference is bit for bit the released pass with the option."""
    torch.manual_seed(0)
    released = ViTAStereoModel(tiny_config()).eval()
    variant = ViTAStereoModel(tiny_config(**option)).eval()
    variant.load_state_dict(released.state_dict())
    left, right = random_pair(batch_size=8, height=64, width=128)
    with torch.no_grad():
        expected = released(left, right, num_iterations=2).predicted_disparity
        torch.testing.assert_close(variant(left, right, num_iterations=2).predicted_disparity, expected, rtol=0, atol=0)
    return released, variant, left, right


def test_the_start_noise_perturbs_training_passes_only():
    released, noisy, left, right = released_and_with(igev_refinement_start_noise=8.0)
    with torch.no_grad():
        released.train(), noisy.train()
        torch.manual_seed(1)
        start = refinement_starts(released, left, right)
        torch.manual_seed(1)
        perturbed = refinement_starts(noisy, left, right)
    moved = (perturbed - start).flatten(1).abs().amax(dim=1) > 0
    assert 0 < moved.sum() < 8  # some pairs of the batch start from the initial estimate itself
    torch.testing.assert_close(perturbed[~moved], start[~moved], rtol=0, atol=0)


def test_the_lookup_volume_dropout_hides_the_volume_from_some_pairs_of_training_passes_only():
    _, dropping, left, right = released_and_with(igev_lookup_volume_dropout=0.5)
    lookups = []
    handle = dropping.backend.update_block.encoder.register_forward_hook(
        lambda module, inputs, output: lookups.append(inputs[1].detach())
    )
    try:
        with torch.no_grad():
            dropping.train()
            dropping(left, right, num_iterations=2, output_disparity_predictions=True)
    finally:
        handle.remove()
    radius, levels = dropping.backend.radius, dropping.config.igev_correlation_levels
    volume = torch.tensor(([True] * 8 * (2 * radius + 1) + [False] * (2 * radius + 1)) * levels)
    for lookup in lookups:  # per pair: the volume's channels all zero, or none of them; the correlation always read
        hidden = (lookup[:, volume] == 0).flatten(1).all(1)
        assert 0 < hidden.sum() < 8
        assert (lookup[~hidden][:, volume] != 0).any() and (lookup[:, ~volume] != 0).flatten(1).any(1).all()
    assert torch.equal((lookups[0][:, volume] == 0).flatten(1).all(1), hidden)  # the same pairs at every iteration


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"igev_lookup_volume_dropout": 1.0}, r"igev_lookup_volume_dropout must be a probability in \[0, 1\)"),
        ({"igev_lookup_volume_dropout": -0.1}, r"igev_lookup_volume_dropout must be a probability in \[0, 1\)"),
        ({"backend": "crestereo", "igev_lookup_volume_dropout": 0.5}, "igev_lookup_volume_dropout is an IGEV option"),
        ({"igev_refinement_start_noise": -1.0}, "igev_refinement_start_noise must be a non-negative number"),
        ({"igev_refinement_start_noise": float("nan")}, "igev_refinement_start_noise must be a non-negative number"),
        ({"backend": "gmstereo", "igev_refinement_start_noise": 2.0}, "is an IGEV option; the gmstereo back end"),
    ],
)
def test_a_bad_start_noise_is_refused_in_one_line(overrides, message):
    with pytest.raises(StrictDataclassClassValidationError, match=message):
        tiny_config(**overrides)
