"""The bfloat16 weight copies kept between CPU autocast passes: the same output bit for bit, remade when a weight
changes, the float32 parameters back after every pass."""

import copy
import pickle

import pytest
import torch

from vitas_hf import autocast_weights, hardware
from vitas_hf.autocast_weights import AutocastWeightCache

from .helpers import random_pair, tiny_backend_model

BACKENDS = ["igev", "gmstereo", "crestereo"]


@pytest.fixture
def native(monkeypatch):
    """Native bfloat16 as the library's routes ask it, on any CPU (where it is not, PyTorch emulates the tiny model's
    bfloat16 convolutions)."""
    monkeypatch.setattr(hardware, "native_bfloat16", lambda device: True)


def autocast_pass(model, left, right, **kwargs) -> torch.Tensor:
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        return model(left, right, **kwargs).predicted_disparity


def uncached_pass(model, left, right, monkeypatch, **kwargs) -> torch.Tensor:
    with monkeypatch.context() as patch:
        patch.setattr(autocast_weights, "applies", lambda device: False)
        return autocast_pass(model, left, right, **kwargs)


def float32_parameters(model) -> dict[str, torch.Tensor]:
    return dict(model.named_parameters())


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_autocast_pass_with_the_copies_gives_autocasts_output_bit_for_bit(backend, native, monkeypatch):
    model = tiny_backend_model(backend).eval()
    left, right = random_pair(batch_size=2, height=64, width=192)
    expected = uncached_pass(model, left, right, monkeypatch, num_iterations=2)
    parameters = float32_parameters(model)
    first, second = (autocast_pass(model, left, right, num_iterations=2) for _ in range(2))
    assert len(model._autocast_weights) > 0
    torch.testing.assert_close(first, expected, rtol=0, atol=0)
    torch.testing.assert_close(second, expected, rtol=0, atol=0)
    # after the pass the layers hold their float32 parameters again, and a float32 pass runs
    assert all(parameters[name] is parameter for name, parameter in model.named_parameters())
    assert all(parameter.dtype == torch.float32 for parameter in model.parameters())
    with torch.no_grad():
        assert model(left, right, num_iterations=2).predicted_disparity.dtype == torch.float32


def test_a_changed_weight_is_copied_again(model, native, monkeypatch):
    model = copy.deepcopy(model)
    left, right = random_pair(height=64, width=128)
    autocast_pass(model, left, right)
    layer = model.backbone.encoder.layer[0].mlp.fc1
    with torch.no_grad():
        layer.weight.mul_(1.5)  # in place, as load_state_dict writes
    torch.testing.assert_close(
        autocast_pass(model, left, right), uncached_pass(model, left, right, monkeypatch), rtol=0, atol=0
    )
    model.to_channels_last()  # new tensors for the convolutions' weights
    layer.weight = torch.nn.Parameter(layer.weight.detach() * 0.5)  # a new parameter
    torch.testing.assert_close(
        autocast_pass(model, left, right), uncached_pass(model, left, right, monkeypatch), rtol=0, atol=0
    )


def test_the_copies_are_made_only_for_an_inference_pass_under_cpu_autocast_to_bfloat16(model, native):
    model = copy.deepcopy(model)
    left, right = random_pair(height=64, width=128)
    with torch.no_grad():
        model(left, right, num_iterations=1)  # float32
    with torch.autocast("cpu", torch.bfloat16):
        model(left, right, num_iterations=1)  # records gradients
    assert len(model._autocast_weights) == 0
    autocast_pass(model, left, right, num_iterations=1)
    assert len(model._autocast_weights) > 0
    model.train()  # training moves the weights: the copies go
    assert len(model._autocast_weights) == 0


def test_no_copies_where_bfloat16_is_not_native(model, monkeypatch):
    monkeypatch.setattr(hardware, "native_bfloat16", lambda device: False)
    model = copy.deepcopy(model)
    autocast_pass(model, *random_pair(height=64, width=128), num_iterations=1)
    assert len(model._autocast_weights) == 0


def test_a_failed_pass_puts_the_float32_parameters_back(model, native):
    model = copy.deepcopy(model)
    parameters = float32_parameters(model)

    def fail(*args, **kwargs):
        raise RuntimeError("the back end failed")

    model.backend.forward = fail
    with pytest.raises(RuntimeError, match="the back end failed"):
        autocast_pass(model, *random_pair(height=64, width=128))
    assert all(parameters[name] is parameter for name, parameter in model.named_parameters())


def test_a_copied_or_pickled_model_starts_with_no_copies(model, native):
    model = copy.deepcopy(model)
    autocast_pass(model, *random_pair(height=64, width=128), num_iterations=1)
    assert len(copy.deepcopy(model)._autocast_weights) == 0
    cache = model._autocast_weights
    assert len(cache) > 0
    assert len(pickle.loads(pickle.dumps(cache))) == 0
    assert isinstance(copy.deepcopy(AutocastWeightCache()), AutocastWeightCache)
