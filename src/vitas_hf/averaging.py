"""
Weight-space averaging of ViTAStereo checkpoints of one architecture: a "model soup" of runs fine-tuned from the
same model (Wortsman et al., ICML 2022), or, with two models, the interpolation between a model and its fine-tuned
successor (WiSE-FT, Wortsman et al., CVPR 2022), which often keeps what each does best. Both models must come from
one training lineage: the average of unrelated random initialisations is not a working model.

    from vitas_hf.averaging import average_weights

    model = average_weights(["models/vitastereo-small-synthetic", "outputs/run/final"], [0.5, 0.5])
    model.save_pretrained("outputs/soup")

`scripts/average_weights.py` is the same on the command line.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Sequence

import torch

from .modeling_vitastereo import ViTAStereoModel

ModelOrPath = ViTAStereoModel | str | os.PathLike


def _load(model: ModelOrPath) -> ViTAStereoModel:
    if isinstance(model, ViTAStereoModel):
        return model
    return ViTAStereoModel.from_pretrained(model, dtype=torch.float32)


def check_weights(weights: Sequence[float] | None, count: int) -> list[float]:
    """The averaging weights for `count` models: `weights` checked (one per model, non-negative, summing to 1), or
    the uniform weights when None. Raises `ValueError` naming what is wrong."""
    if weights is None:
        return [1.0 / count] * count
    weights = [float(weight) for weight in weights]
    if len(weights) != count:
        raise ValueError(f"{len(weights)} weights for {count} models; give one weight per model")
    if any(not math.isfinite(weight) or weight < 0 for weight in weights):
        raise ValueError(f"averaging weights must be finite and non-negative, got {weights}")
    if not math.isclose(sum(weights), 1.0, abs_tol=1e-6):
        raise ValueError(f"averaging weights must sum to 1, got {weights} (sum {sum(weights):g})")
    return weights


def average_weights(models: Sequence[ModelOrPath], weights: Sequence[float] | None = None) -> ViTAStereoModel:
    """
    The model whose floating-point parameters and buffers are `sum_i weights[i] * models[i]`'s, computed in float32
    and stored in the first model's dtype, with the first model's config (its evaluation iterations, for example).
    Integer buffers (BatchNorm's batch counters) are the first model's.

    Args:
        models: [`ViTAStereoModel`]s or folders that `from_pretrained` loads (in float32), all of one architecture:
            the same state-dict names and shapes.
        weights: one non-negative weight per model, summing to 1; by default the uniform average.

    Raises:
        ValueError: no models, bad weights, or models whose architectures differ (the first differing tensor named).
    """
    if not models:
        raise ValueError("average_weights needs at least one model")
    weights = check_weights(weights, len(models))
    loaded = [_load(model) for model in models]
    states = [model.state_dict() for model in loaded]
    reference = states[0]
    for index, state in enumerate(states[1:], start=1):
        for name in reference.keys() | state.keys():
            if name not in state or name not in reference or state[name].shape != reference[name].shape:
                shapes = [tuple(s[name].shape) if name in s else "missing" for s in (reference, state)]
                raise ValueError(
                    f"model {index} has another architecture than model 0: tensor {name!r} is {shapes[1]} there "
                    f"and {shapes[0]} in model 0"
                )
    averaged = {}
    for name, tensor in reference.items():
        if tensor.is_floating_point():
            total = sum(weight * state[name].float() for weight, state in zip(weights, states, strict=True))
            averaged[name] = total.to(tensor.dtype)
        else:
            averaged[name] = tensor.clone()
    result = copy.deepcopy(loaded[0])
    result.load_state_dict(averaged)
    return result


__all__ = [
    "ModelOrPath",
    "average_weights",
    "check_weights",
]
