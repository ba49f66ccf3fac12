"""The faster and leaner computations compute what they replaced (the fused GRU gates; the window attention and the
correlation volume are checked against loops in `test_numerics.py`), and the memory estimate grows with the size,
matches a measured peak and refuses passes that would not fit, in the pipeline and in `vitas-hf predict`."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import torch
from transformers import pipeline

from tests.helpers import random_pair, tiny_config, tiny_model
from vitas_hf import ViTAStereoModel
from vitas_hf.backends import BACKEND_CLASSES
from vitas_hf.backends.igev.update import ConvGRU
from vitas_hf.cli import main
from vitas_hf.configuration_vitastereo import BACKENDS
from vitas_hf.hardware import auto_dtype
from vitas_hf.memory import InsufficientMemoryError, check_inference_memory, estimate_inference_memory


def test_fused_gru_gates_are_the_separate_convolutions_and_train_both():
    torch.manual_seed(0)
    gru = ConvGRU(8, 6)
    hidden, inputs = torch.randn(1, 8, 5, 7), torch.randn(1, 6, 5, 7)
    cz, cr, cq = torch.randn(3, 1, 8, 5, 7)
    hx = torch.cat((hidden, inputs), dim=1)
    z, r = torch.sigmoid(gru.convz(hx) + cz), torch.sigmoid(gru.convr(hx) + cr)
    q = torch.tanh(gru.convq(torch.cat((r * hidden, inputs), dim=1)) + cq)
    expected = (1 - z) * hidden + z * q
    expected.sum().backward()
    expected_grads = [gru.convz.weight.grad.clone(), gru.convr.weight.grad.clone()]
    gru.zero_grad()

    out = gru(hidden, (torch.cat((cz, cr), dim=1), cq), gru.gate_parameters(), inputs)
    torch.testing.assert_close(out, expected)
    out.sum().backward()
    torch.testing.assert_close(gru.convz.weight.grad, expected_grads[0])
    torch.testing.assert_close(gru.convr.weight.grad, expected_grads[1])


def test_state_dict_keeps_the_separate_gate_weights():
    keys = tiny_model().state_dict()
    assert "backend.update_block.gru04.convz.weight" in keys and "backend.update_block.gru04.convr.weight" in keys


@pytest.mark.parametrize("backend", BACKENDS)
def test_memory_estimate_grows_with_size_batch_and_precision(backend):
    config = tiny_config(backend=backend)
    sizes = [(128, 256), (256, 256), (256, 512), (512, 1024), (1024, 1536), (2048, 3008)]
    estimates = [estimate_inference_memory(config, size) for size in sizes]
    assert estimates == sorted(estimates) and len(set(estimates)) == len(estimates)
    assert estimate_inference_memory(config, (256, 512), batch_size=2) > estimates[2]
    assert estimate_inference_memory(config, (256, 512), torch.bfloat16) < estimates[2]


def test_only_gmstereo_memory_grows_with_the_square_of_the_pixels():
    """GMStereo's global propagation attends over every pair of 1/8 pixels; the other back ends are local."""
    growth = {}
    for backend in BACKENDS:
        estimate = BACKEND_CLASSES[backend].estimate_memory
        growth[backend] = estimate(tiny_config(backend=backend), (1024, 2048)) / estimate(
            tiny_config(backend=backend), (512, 1024)
        )
    assert growth.pop("gmstereo") > 8  # 4x the pixels: 16x the quadratic term
    assert all(ratio < 4.5 for ratio in growth.values()), growth


@pytest.mark.slow  # starts a process per back end and size
@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux's resettable VmHWM")
@pytest.mark.parametrize("backend", BACKENDS)
def test_memory_estimate_is_within_2x_of_the_measured_peak_at_two_sizes(backend):
    """The peak resident-set rise of one pass in a fresh process (as the check runs before a first pass), by the
    benchmark that docs/performance.md quotes (there at 256 x 512 and 512 x 1024; here 384 x 768, a size between)."""
    root = Path(__file__).resolve().parents[1]
    command = [sys.executable, "benchmarks/measure_memory.py", "--backends", backend, "--sizes", "256x512", "384x768"]
    run = subprocess.run(command, cwd=root, capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in run.stdout.splitlines()]
    assert [row["size"] for row in rows] == ["256x512", "384x768"]
    assert all(0.5 <= row["ratio"] <= 2 for row in rows), rows


def test_memory_check_refuses_with_the_estimate_and_a_max_size_that_fits():
    config = tiny_config()
    limit = estimate_inference_memory(config, (512, 768))
    assert check_inference_memory(config, (512, 768), torch.float32, limit) == limit
    with pytest.raises(InsufficientMemoryError, match=r"needs about .* GiB.*--max-size (\d+)") as error:
        check_inference_memory(config, (1024, 1536), torch.float32, limit)
    side = int(error.value.args[0].split("--max-size ")[1].split(")")[0])
    assert side % config.padding_multiple == 0 and side <= 768
    scaled = (math.ceil(1024 * side / 1536 / 64) * 64, side)
    assert estimate_inference_memory(config, scaled) <= limit


def test_pipeline_refuses_a_pair_over_the_memory_limit():
    stereo = pipeline("stereo-matching", model=tiny_model())
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (64, 128, 3), dtype=np.uint8) for _ in range(2))
    dtype, _ = auto_dtype("cpu")  # what the pipeline computes in
    smallest = estimate_inference_memory(stereo.model.config, (64, 64), dtype)
    with pytest.raises(InsufficientMemoryError, match=r"max_size=64 \(--max-size 64\)"):
        stereo((left, right), memory_limit=smallest, num_iterations=1)
    with pytest.raises(InsufficientMemoryError, match=r"than the 9.5e-07 GiB allowed: no smaller input fits"):
        stereo((left, right), memory_limit=1024, num_iterations=1)
    result = stereo((left, right), memory_limit=float("inf"), num_iterations=1)
    assert result["predicted_disparity"].shape == (64, 128)


def test_predict_cli_reports_a_pair_over_the_memory_limit(tmp_path, capsys):
    model_dir = tmp_path / "model"
    tiny_model().save_pretrained(model_dir)
    rng = np.random.default_rng(0)
    for name in ("left.png", "right.png"):
        PIL.Image.fromarray(rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)).save(tmp_path / name)
    argv = ["predict", "--model", str(model_dir), "--left", str(tmp_path / "left.png")]
    argv += ["--right", str(tmp_path / "right.png"), "--output", str(tmp_path / "out"), "--memory-limit", "1e-6"]
    assert main(argv) == 1
    error = capsys.readouterr().err
    assert "needs about" in error and "more than the 1e-06 GiB allowed: no smaller input fits" in error
    assert not (tmp_path / "out" / "left_disp.pfm").exists()


def test_bfloat16_weights_give_float32_disparity(tmp_path, native_bfloat16):
    tiny_model().save_pretrained(tmp_path)
    model = ViTAStereoModel.from_pretrained(tmp_path, dtype=torch.bfloat16).eval()
    assert model.dtype == torch.bfloat16
    with torch.inference_mode():
        output = model(*random_pair(1, 64, 128), num_iterations=2)
    assert output.predicted_disparity.dtype == torch.float32
    assert torch.isfinite(output.predicted_disparity).all()


def test_position_embeddings_cached_under_inference_mode_serve_training():
    model = tiny_model()
    left, right = random_pair(1, 64, 128, seed=3)
    with torch.inference_mode():
        model(left, right, num_iterations=1)
    model.train()
    loss = model(left, right, labels=torch.full((1, 64, 128), 3.0), num_iterations=1).loss
    loss.backward()
    assert model.adapter.cam[0].layers[0].self_attention.query.weight.grad is not None
