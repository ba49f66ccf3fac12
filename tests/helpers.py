"""Shared helpers for the test suite: the one place that builds tiny random-init models and inputs."""

from __future__ import annotations

import torch

from vitas_hf import ViTAStereoConfig, ViTAStereoModel


def tiny_config(**overrides) -> ViTAStereoConfig:
    """A ViTAStereo config small enough for CPU tests (a 4-block, 32-wide DINOv2 and a narrow back end)."""
    backbone = dict(
        model_type="dinov2",
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        patch_size=14,
        image_size=56,
        out_indices=[1, 2, 3, 4],
        apply_layernorm=True,
        reshape_hidden_states=True,
    )
    backbone.update(overrides.pop("backbone", {}))
    kwargs = dict(
        backbone_config=backbone,
        sdm_channels=[16, 16, 32, 32],
        pafm_num_heads=4,
        max_disparity=64,
        igev_hidden_dims=[32, 32, 32],
        train_iterations=3,
        eval_iterations=2,
        num_trainable_backbone_layers=1,
    )
    kwargs.update(overrides)
    return ViTAStereoConfig(**kwargs)


def tiny_model(seed: int = 0, **overrides) -> ViTAStereoModel:
    """A random-init tiny model in eval mode, the same weights for the same seed."""
    torch.manual_seed(seed)
    return ViTAStereoModel(tiny_config(**overrides)).eval()


def random_pair(batch_size: int = 1, height: int = 64, width: int = 128, seed: int = 0):
    """A normalised-looking random stereo pair of shape (B, 3, H, W) each."""
    generator = torch.Generator().manual_seed(seed)
    left = torch.randn(batch_size, 3, height, width, generator=generator)
    right = torch.roll(left, shifts=-3, dims=-1) + 0.05 * torch.randn(left.shape, generator=generator)
    return left, right
