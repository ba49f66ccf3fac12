"""The structure weights of the training losses: depth-edge and thin-structure pixels weighted above the others, the
released losses unchanged at weights 1."""

from __future__ import annotations

import pytest
import torch

from vitas_hf.losses import flow_sequence_loss, sequence_loss, smooth_l1_sequence_loss, structure_weights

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
def test_each_back_end_trains_with_the_weights_of_its_config(backend):
    """The config's loss weights reach the back end's loss: the same weights and forward pass, another loss."""
    left, right = torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128)
    labels = torch.full((1, 64, 128), 8.0)
    labels[..., 60:63] = 20.0
    losses = []
    for thin_weight in (1.0, 20.0):
        model = tiny_backend_model(backend, loss_thin_weight=thin_weight).train()
        torch.manual_seed(1)
        losses.append(model(left, right, labels=labels).loss)
    assert torch.isfinite(losses[1]) and not torch.allclose(losses[0], losses[1])
