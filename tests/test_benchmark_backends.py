"""`benchmarks/benchmark_backends.py`, the command behind the back-end table of docs/model.md: it counts every back end
on the meta device (no compute), where `torch.autocast` does not exist."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.helpers import load_script, tiny_config
from vitas_hf import ViTAStereoModel
from vitas_hf.configuration_vitastereo import BACKENDS

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "benchmark_backends.py"


@pytest.mark.slow  # the benchmark end to end on every back end
def test_the_benchmark_counts_every_backend(tmp_path, capsys):
    tiny_config().save_pretrained(tmp_path)
    load_script(BENCHMARK).main(["--config", str(tmp_path), "--height", "64", "--width", "128"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [row["backend"] for row in rows] == list(BACKENDS)
    for row in rows:
        with torch.device("meta"):  # the sizes counted are the config's
            parameters = sum(p.numel() for p in ViTAStereoModel(tiny_config(backend=row["backend"])).parameters())
        assert row["parameters_m"] == parameters / 1e6
        assert row["gflops"] > 0 and 0 < row["backend_parameters_m"] < row["parameters_m"], row
