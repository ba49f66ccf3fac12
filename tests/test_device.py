"""
The model, the pipeline, a training step and an exported program on the device of `--device` (or
`VITAS_TEST_DEVICE`; default cpu), against the CPU float32 reference. `benchmarks/gpu_benchmarks.sh` runs this file
with `--device cuda` on a GPU machine; on CUDA the forward pass also runs under CUDA's sync-debug mode "error", so any
host-device synchronisation in the iteration loop (an `.item()`, a `.cpu()`, a mask built on the host) fails it.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from tests.helpers import random_pair, tiny_backend_model, tiny_model
from vitas_hf import StereoMatchingPipeline, hardware
from vitas_hf.configuration_vitastereo import BACKENDS

TOLERANCE_PX = 1e-3


def no_host_syncs(device: torch.device):
    """CUDA's sync-debug mode "error" (a host-device synchronisation raises); nothing elsewhere."""
    if device.type != "cuda":
        return contextlib.nullcontext()

    @contextlib.contextmanager
    def mode():
        torch.cuda.set_sync_debug_mode("error")
        try:
            yield
        finally:
            torch.cuda.set_sync_debug_mode("default")

    return mode()


@pytest.mark.parametrize("backend", BACKENDS)
def test_forward_on_the_device_matches_the_cpu(device, backend):
    model = tiny_backend_model(backend)
    left, right = random_pair(1, 64, 128)
    with torch.no_grad():
        expected = model(left, right, num_iterations=2).predicted_disparity
        model.to(device)
        on_device = (left.to(device), right.to(device))
        with no_host_syncs(device):
            disparity = model(*on_device, num_iterations=2).predicted_disparity
    assert disparity.device.type == device.type and disparity.dtype == torch.float32
    torch.testing.assert_close(disparity.cpu(), expected, rtol=0, atol=TOLERANCE_PX)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_autocast_on_the_device_gives_finite_float32_disparities(device, dtype):
    if device.type == "cpu" and dtype == torch.float16:
        pytest.skip("float16 is for GPUs: on the CPU PyTorch emulates it (minutes for the tiny model)")
    if device.type == "cuda" and dtype == torch.bfloat16 and not torch.cuda.is_bf16_supported():
        pytest.skip("this CUDA device has no bfloat16")
    model = tiny_model().to(device)
    left, right = (view.to(device) for view in random_pair(1, 64, 128))
    with torch.no_grad(), torch.autocast(device.type, dtype=dtype):
        reference = model(left, right, num_iterations=2).predicted_disparity
    assert reference.dtype == torch.float32 and torch.isfinite(reference).all()


def test_pipeline_on_the_device(device):
    stereo = StereoMatchingPipeline(model=tiny_model(), device=device)
    views = [np.random.default_rng(seed).integers(0, 256, (40, 90, 3), dtype=np.uint8) for seed in (1, 2)]
    result = stereo(tuple(views), num_iterations=2, focal_length=500.0, baseline=0.2)
    assert result["predicted_disparity"].shape == (40, 90) and torch.isfinite(result["depth"]).all()
    assert stereo.model.device.type == device.type
    assert hardware.resolve_dtype("auto", device) in (torch.float32, torch.bfloat16)


def test_a_training_step_on_the_device(device):
    model = tiny_model(pafm_drop_path=0.0).to(device).train()
    model.freeze_batch_norm()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    left, right = (view.to(device) for view in random_pair(2, 64, 128))
    labels = torch.rand(2, 64, 128, device=device) * 30
    loss = model(left, right, labels=labels, num_iterations=2).loss
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_an_exported_program_runs_on_the_device(device):
    if device.type == "cpu":
        pytest.skip("on the CPU, tests/test_export.py checks the exported programs")
    model = tiny_model().to(device)
    left, right = (view.to(device) for view in random_pair(1, 64, 128))
    with torch.no_grad():
        expected = model(left, right, num_iterations=2).predicted_disparity
    from vitas_hf.export import export_program

    program = export_program(model, 64, 128, num_iterations=2)
    with torch.no_grad():
        torch.testing.assert_close(program.module()(left, right), expected, rtol=0, atol=TOLERANCE_PX)
