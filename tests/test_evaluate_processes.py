"""`examples/evaluate.py` under `accelerate launch` with 2 CPU processes gives the metrics of one process on an odd
number of frames: every frame counted once (the padding Accelerate adds to even out the last batch is dropped)."""

from __future__ import annotations

import json

import pytest

from tests.helpers.dataset_writers import write_folder
from tests.helpers.training import EVALUATE, run
from tests.test_folder_dataset import load_example

pytestmark = pytest.mark.slow  # starts examples/evaluate.py under accelerate launch on 2 CPU processes


def test_two_processes_give_the_metrics_of_one_on_an_odd_number_of_frames(tmp_path, model, fresh_accelerate_state):
    model.save_pretrained(tmp_path / "model")
    write_folder(tmp_path / "data", stems=tuple("abcde"), height=64, width=128, density=0.5, disparity_suffix=".png")
    arguments = ["--model_name_or_path", str(tmp_path / "model"), "--dataset", "folder", "--data_root",
                 str(tmp_path / "data"), "--split", "all"]  # fmt: skip
    one = load_example("evaluate").main([*arguments, "--output_dir", str(tmp_path / "one")])

    run(EVALUATE, *arguments, "--output_dir", str(tmp_path / "two"), num_processes=2)
    two = json.loads((tmp_path / "two/metrics.json").read_text())
    assert two["settings"]["num_processes"] == 2 and one["settings"]["num_processes"] == 1
    assert one["num_images"] == two["num_images"] == 5
    for name, value in one.items():
        if isinstance(value, float) and name != "seconds_per_pair":
            assert two[name] == pytest.approx(value, rel=1e-5, abs=1e-6, nan_ok=True), name
    rows = [json.loads(line) for line in (tmp_path / "two/per_image.jsonl").read_text().splitlines()]
    assert sorted(row["frame_id"] for row in rows) == list("abcde")  # each frame once
