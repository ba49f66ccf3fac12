"""The options of the training losses: depth-edge and thin-structure pixels weighted above the others, a robust error
that lets gross errors pull less, and the released losses unchanged at weights 1 without it."""

from __future__ import annotations

import math

import pytest
import torch

from vitas_hf.losses import (
    flow_sequence_loss,
    robust_error,
    sequence_loss,
    sequence_loss_terms,
    smooth_l1_sequence_loss,
    structure_weights,
)

from .helpers import tiny_backend_model

BACKGROUND, ROD = 10.0, 30.0


def rod_scene(height: int = 24, width: int = 40, rod: slice = slice(18, 21)) -> torch.Tensor:
    """(1, H, W) ground truth: a far plane with a vertical rod 3 px wide in front of it."""
    target = torch.full((1, height, width), BACKGROUND, dtype=torch.float64)
    target[..., rod] = ROD
    return target


def test_weights_mark_the_rod_and_the_background_beside_it():
    weights = structure_weights(rod_scene(), edge_weight=2.0, thin_weight=5.0)
    row = weights[0, 12].tolist()
    # the rod (columns 18-20) is thin; the edges are between 17|18 and 20|21, so 2 more px each side are edge pixels
    assert row[18:21] == [5.0] * 3
    assert row[15:18] == row[21:24] == [2.0] * 3
    assert row[:15] == [1.0] * 15 and row[24:] == [1.0] * 16
    assert structure_weights(rod_scene(), 1.0, 1.0) is None
    with pytest.raises(ValueError, match="loss weights must be positive"):
        structure_weights(rod_scene(), edge_weight=0.0)


@pytest.mark.parametrize("thin_weight", [1.0, 5.0])
def test_sequence_loss_is_the_weighted_mean_of_the_error(thin_weight):
    """An error of 1 px on the rod alone: the mean is the rod's share of the weights, times 1."""
    target = rod_scene()
    error = torch.zeros_like(target)
    error[..., 18:21] = 1.0
    loss = sequence_loss(target, [target + error], target, edge_weight=2.0, thin_weight=thin_weight)
    rod, edge, rest = 3 * 24, 6 * 24, 31 * 24
    expected = thin_weight * rod / (thin_weight * rod + 2.0 * edge + rest)
    assert loss.item() == pytest.approx(expected, rel=1e-12)


def test_unknown_pixels_count_neither_in_the_weights_nor_in_the_mean():
    """A band of unknown ground truth beside the rod adds no edge and no weight: the same loss as the rod alone."""
    target = rod_scene(width=46)
    error = torch.zeros_like(target)
    error[..., 18:21] = 1.0
    target[..., 40:] = 0.0  # unknown: no jump to 0 makes an edge, and the error there is not counted
    error[..., 40:] = 100.0
    loss = sequence_loss(target, [target + error], target, edge_weight=2.0, thin_weight=5.0)
    assert loss.item() == pytest.approx(5.0 * 72 / (5.0 * 72 + 2.0 * 144 + 31 * 24), rel=1e-12)


def test_every_loss_is_the_released_one_at_weights_1_and_changes_with_them():
    torch.manual_seed(0)
    target = rod_scene().float()
    predictions = [target + torch.randn_like(target) for _ in range(3)]
    released = (
        sequence_loss(predictions[0], predictions, target),
        smooth_l1_sequence_loss(predictions, target),
        flow_sequence_loss(predictions, [torch.zeros_like(target)] * 3, target),
    )
    same = (
        sequence_loss(predictions[0], predictions, target, edge_weight=1.0, thin_weight=1.0),
        smooth_l1_sequence_loss(predictions, target, edge_weight=1.0, thin_weight=1.0),
        flow_sequence_loss(predictions, [torch.zeros_like(target)] * 3, target, edge_weight=1.0, thin_weight=1.0),
    )
    weighted = (
        sequence_loss(predictions[0], predictions, target, thin_weight=5.0),
        smooth_l1_sequence_loss(predictions, target, thin_weight=5.0),
        flow_sequence_loss(predictions, [torch.zeros_like(target)] * 3, target, thin_weight=5.0),
    )
    for name, a, b, c in zip(("igev", "gmstereo", "crestereo"), released, same, weighted, strict=True):
        assert torch.equal(a, b), name
        assert not torch.allclose(a, c), name


@pytest.mark.parametrize("backend", ["igev", "gmstereo", "crestereo"])
@pytest.mark.parametrize("option", [{"loss_thin_weight": 20.0}, {"loss_robust_scale": 1.0}])
def test_each_back_end_trains_with_the_loss_options_of_its_config(backend, option):
    """The config's loss options reach the back end's loss: the same weights and forward pass, another loss."""
    left, right = torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128)
    labels = torch.full((1, 64, 128), 8.0)
    labels[..., 60:63] = 20.0
    losses = []
    for overrides in ({}, option):
        model = tiny_backend_model(backend, **overrides).train()
        torch.manual_seed(1)
        losses.append(model(left, right, labels=labels).loss)
    assert torch.isfinite(losses[1]) and not torch.allclose(losses[0], losses[1])


def test_robust_error_is_about_the_error_below_its_scale_and_pulls_less_above():
    error = torch.tensor([0.0, 0.01, 1.0, 3.0, 30.0, 300.0], dtype=torch.float64, requires_grad=True)
    robust = robust_error(error, 3.0)
    assert torch.allclose(robust, 3.0 * torch.log1p(error / 3.0))
    assert robust[0] == 0 and robust[1].item() == pytest.approx(0.01, rel=2e-3)
    assert torch.all(robust[1:] < error[1:])
    robust.sum().backward()
    assert torch.allclose(error.grad, 3.0 / (3.0 + error.detach()))  # the share of L1's gradient: 1 at 0, 1/101 at 300
    assert robust_error(error, None) is error
    for scale in (-1.0, 0.0, math.inf, math.nan):
        with pytest.raises(ValueError, match=f"the robust scale must be a positive number of pixels, got {scale}"):
            robust_error(error, scale)


def test_every_loss_counts_each_pixels_error_through_the_robust_scale():
    """A uniform error of 6 px on every prediction: each loss is the released one with every pixel's term l (6, or
    smooth-L1's 5.5) replaced by 3 log(1 + l / 3); with weights, as a weighted mean of those equal terms."""
    target = rod_scene()
    predictions = [target + 6.0] * 3
    robust_six, smooth_six = 3.0 * math.log1p(6.0 / 3.0), 3.0 * math.log1p(5.5 / 3.0)  # smooth-L1(6) = 5.5
    decay = 0.9 ** (15 / 2)
    options = {"edge_weight": 2.0, "thin_weight": 5.0, "robust_scale": 3.0}
    expected = {
        "igev": (
            sequence_loss(predictions[0], predictions, target, **options),
            smooth_six + robust_six * (decay**2 + decay + 1),
        ),
        "gmstereo": (smooth_l1_sequence_loss(predictions, target, **options), smooth_six * (0.81 + 0.9 + 1)),
        # CREStereo's mean also counts the vertical component, 0 here, as half the values
        "crestereo": (
            flow_sequence_loss(predictions, [torch.zeros_like(target)] * 3, target, **options),
            robust_six / 2 * (0.64 + 0.8 + 1),
        ),
    }
    for name, (loss, value) in expected.items():
        assert loss.item() == pytest.approx(value, rel=1e-9), name
    released = sequence_loss(predictions[0], predictions, target, edge_weight=2.0, thin_weight=5.0)
    assert released.item() == pytest.approx(5.5 + 6.0 * (decay**2 + decay + 1), rel=1e-9)


def test_the_robust_scale_shifts_the_pull_from_gross_errors_to_near_misses():
    """Half the pixels off by 1 px, half by 40 px: under L1 both halves pull alike; under the robust error at
    3 px the near misses pull 43 / 4 times harder than the gross errors."""
    target = rod_scene()
    prediction = (target + torch.where(torch.arange(40) < 20, 1.0, 40.0)).requires_grad_()
    for scale, ratio in ((None, 1.0), (3.0, 43.0 / 4.0)):
        prediction.grad = None
        sequence_loss(target, [prediction], target, robust_scale=scale).backward()
        near, gross = prediction.grad[0, :, :20].mean(), prediction.grad[0, :, 20:].mean()
        assert (near / gross).item() == pytest.approx(ratio, rel=1e-9), scale


def test_the_sequence_loss_is_its_terms_added_in_order():
    torch.manual_seed(0)
    target = torch.rand(2, 12, 20) * 30
    initial = target + torch.randn_like(target) * 4
    predictions = [target + torch.randn_like(target) * (3 - i) for i in range(3)]
    options = {"edge_weight": 2.0, "thin_weight": 5.0, "robust_scale": 2.0}
    terms = sequence_loss_terms(initial, predictions, target, **options)
    assert len(terms) == 4
    assert torch.equal(sum(terms[1:], terms[0]), sequence_loss(initial, predictions, target, **options))
    # the last update weighs 1, the first gamma ** 15 (the released weights, whatever the count)
    last_alone = sequence_loss_terms(initial, [predictions[-1]], target, **options)[1]
    torch.testing.assert_close(terms[-1], last_alone)
    first_weight = terms[1] / sequence_loss_terms(initial, [predictions[0]], target, **options)[1]
    torch.testing.assert_close(first_weight, torch.tensor(0.9**15))
