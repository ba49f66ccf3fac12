"""The backbone's position-embedding interpolation under `torch.export` with dynamic sizes, with opt_einsum enabled:
PyTorch hands a three-operand `torch.einsum` to opt_einsum's path search when the package is installed, and the
chosen path fixes the traced sizes in the exported graph (a guard `H // 14 == 8` at the second size)."""

from __future__ import annotations

import pytest
import torch

from tests.helpers import tiny_config
from vitas_hf.backbone import build_dinov2_backbone


@pytest.fixture
def opt_einsum_enabled(monkeypatch):
    """opt_einsum's path search on, as wherever the package is installed (it is in the dev extra)."""
    assert torch.backends.opt_einsum.is_available(), "opt_einsum is missing: pip install -e '.[dev]'"
    monkeypatch.setattr(torch.backends.opt_einsum, "enabled", True)
    monkeypatch.setattr(torch.backends.opt_einsum, "strategy", "auto")


@pytest.mark.slow  # exports the backbone with torch.export
def test_the_exported_interpolation_runs_at_sizes_other_than_the_traced_one(opt_einsum_enabled):
    embeddings = build_dinov2_backbone(tiny_config().backbone_config, "original").embeddings.eval()
    patch = embeddings.patch_embeddings.patch_size[0]
    rows, columns = torch.export.Dim("rows", min=2, max=64), torch.export.Dim("columns", min=2, max=64)
    traced = torch.randn(1, 3, patch * 8, patch * 12)
    program = torch.export.export(
        embeddings, (traced,), dynamic_shapes={"pixel_values": {2: patch * rows, 3: patch * columns}}
    )
    for height, width in ((8, 12), (10, 15), (5, 3)):
        pixel_values = torch.randn(1, 3, patch * height, patch * width)
        exported = program.module()(pixel_values)
        assert exported.shape == (1, 1 + height * width, embeddings.position_embeddings.shape[-1])
        torch.testing.assert_close(exported, embeddings(pixel_values), rtol=0, atol=1e-6)
