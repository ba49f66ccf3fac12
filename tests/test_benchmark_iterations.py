"""`benchmarks/benchmark_iterations.py`, the command behind docs/performance.md's adaptive-compute tables, run end to
end on a tiny model at a small size: `auto` stops within the model's own `eval_iterations` whatever `--counts` reaches,
and the video sequences fit a frame shorter than their moving object's full size."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import load_script, tiny_model

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "benchmark_iterations.py"


@pytest.mark.slow  # every part of the benchmark end to end, 6-8 s
def test_the_benchmark_runs_on_a_tiny_model_and_caps_auto_at_its_eval_iterations(tmp_path):
    tiny_model(max_disparity=32, eval_iterations=3).save_pretrained(tmp_path / "model")
    load_script(BENCHMARK).main(
        [
            *("--model", str(tmp_path / "model"), "--scenes-per-kind", "1", "--height", "64", "--width", "128"),
            *("--max-disparity", "24", "--counts", "1", "6", "--tolerances", "0", "--parts", "synthetic", "video"),
            *("--frames", "3", "--threads", "1", "--output", str(tmp_path / "out")),
        ]
    )
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = {row["setting"]: row for row in results["synthetic"]}
    assert rows["fixed 6"]["iterations"] == 6
    assert rows["auto 0 px"]["iterations"] == 3  # tolerance 0 never stops early: it runs eval_iterations, not 6
    assert set(results["video"]) == {
        f"{sequence}/{mode}"
        for sequence in ("static", "moving")
        for mode in ("fixed default", "cold auto", "warm auto, no guard", "warm auto")
    }
    assert all(row["iterations"] <= 3 for row in results["video"].values())
    assert (tmp_path / "out" / "tradeoff.png").stat().st_size > 0
    assert "static/warm auto" in (tmp_path / "out" / "results.md").read_text()
