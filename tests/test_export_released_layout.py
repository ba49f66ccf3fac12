"""The released ViT-L/14 layout exported as a dynamic `torch.export` program at narrow widths: traced at 256 x 512,
run there, at smaller sizes and at a larger one of another aspect ratio, and matching eager PyTorch.

24 blocks, 16 heads, hooks 5/12/18/24, the 37 x 37 position grid of 518 px and the default disparity range; narrow SDM
and GRU widths (the released ones cost minutes on a CPU). The sizes take the grid both ways: 8 to 20 rows and 16 to
32 columns of tokens (one per 16 px) shrink it, the larger size's 48 columns stretch it. The program as traced only:
saving it, translating it to ONNX and the CLI's check sizes (384 x 1280 among them) do not depend on the layout and
are checked on the tiny config in `tests/test_export.py`; the released sizes were checked by `vitas-hf export
--check` (docs/deployment.md)."""

from __future__ import annotations

import pytest

from tests.helpers.export import LayoutExport

pytestmark = pytest.mark.slow  # the module fixture traces the 24-block layout with dynamic shapes

OVERRIDES = dict(
    backbone=dict(
        hidden_size=64,
        num_hidden_layers=24,
        num_attention_heads=16,
        intermediate_size=256,
        image_size=518,
        out_indices=[5, 12, 18, 24],
    ),
    pafm_num_heads=8,
    max_disparity=192,
)
TRACED = (256, 512)
SIZES = [(1, 256, 512), (1, 128, 256), (1, 192, 320), (1, 320, 768)]


@pytest.fixture(scope="module")
def export() -> LayoutExport:
    return LayoutExport(OVERRIDES, TRACED, SIZES)


@pytest.mark.parametrize("size", SIZES)
def test_torch_export_program_matches_eager_at_the_traced_a_smaller_and_a_larger_size(export, size):
    check = export.check(export.program.module(), size)
    print(f"{size}: |program - eager| {check.difference:.3g} px, noise floor {check.noise_floor:.3g} px")
    assert check.passed, check
