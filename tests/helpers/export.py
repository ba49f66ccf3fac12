"""The export tests' model and its one traced program per layout (`tests/test_export*.py`)."""

from __future__ import annotations

from pathlib import Path

import torch

from tests.helpers import random_pair, tiny_model
from vitas_hf import ViTAStereoModel
from vitas_hf.export import (
    ExportCheck,
    ViTAStereoForExport,
    eager_noise_floor,
    export_program,
    onnxruntime_session,
    program_to_onnx,
)

TOLERANCE_PX = 1e-3
NUM_ITERATIONS = 2


def calmed_model(**overrides) -> ViTAStereoModel:
    """A tiny model with its disparity head scaled down to updates of about a pixel per GRU iteration, as a trained
    model makes. Random weights move tens of pixels per iteration and amplify float32 rounding about tenfold per
    iteration (a 1e-6 relative change of the input moves eager PyTorch itself by 1.5e-3 px after two iterations)."""
    model = tiny_model(**overrides)
    with torch.no_grad():
        for parameter in model.backend.update_block.disp_head.conv2.parameters():
            parameter.mul_(0.1)
    return model


def eager(model: ViTAStereoModel, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Eager PyTorch's disparity of the export wrapper, `NUM_ITERATIONS` iterations: (B, H, W)."""
    with torch.no_grad():
        return ViTAStereoForExport(model, NUM_ITERATIONS)(left, right)


class LayoutExport:
    """
    One layout's model, its dynamic program (traced once), and per (batch, height, width) of `sizes` a random pair
    with eager PyTorch's disparity and noise floor (computed once for every format checked); with a `folder`, also
    that program saved and reloaded and its ONNX translation in an ONNX Runtime session.

    Args:
        overrides: config overrides of `tests.helpers.tiny_config`.
        traced: the (height, width) the program is traced at.
        sizes: the (batch, height, width) the checks run at.
        folder: where the program and the ONNX file are written; None checks the program as traced only (saving
            and the ONNX translation do not depend on the layout, and cost as much as the trace).
    """

    def __init__(
        self, overrides: dict, traced: tuple[int, int], sizes: list[tuple[int, int, int]], folder: Path | None = None
    ):
        self.model = model = calmed_model(**overrides)
        self.program = export_program(model, height=traced[0], width=traced[1], num_iterations=NUM_ITERATIONS)
        if folder is not None:
            torch.export.save(self.program, folder / "program.pt2")
            self.reloaded = torch.export.load(folder / "program.pt2").module()
            self.onnx_path = program_to_onnx(self.program, folder / "model.onnx")
            self.session = onnxruntime_session(self.onnx_path)
        self.cases = {}
        for batch_size, height, width in sizes:
            left, right = random_pair(batch_size, height, width, seed=height + width)
            expected = eager(model, left, right)
            floor = eager_noise_floor(ViTAStereoForExport(model, NUM_ITERATIONS), left, right, expected)
            self.cases[batch_size, height, width] = left, right, expected, floor

    def check(self, run_export, size: tuple[int, int, int]) -> ExportCheck:
        """`run_export(left, right)` against eager at `size`, judged by `ExportCheck` with `TOLERANCE_PX`."""
        left, right, expected, floor = self.cases[size]
        with torch.no_grad():
            exported = run_export(left, right)
        assert exported.shape == size
        return ExportCheck((exported - expected).abs().max().item(), floor, TOLERANCE_PX)
