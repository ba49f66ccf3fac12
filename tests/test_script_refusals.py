"""
`examples/finetune_kitti.py` and `examples/evaluate.py`, run as users run them: an argument or input they refuse is
one line `<script>: error: ...` on stderr and exit code 2, before anything is trained, removed or written.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.helpers import tiny_model
from tests.helpers.dataset_writers import write_kitti
from tests.helpers.training import EVALUATE, FINETUNE, command, environment

pytestmark = pytest.mark.slow  # runs the scripts in subprocesses (their refusals: in-process, test_training.py)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("refusals")
    tiny_model().save_pretrained(root / "model")
    write_kitti(root / "kitti", num_frames=3)
    return root


def refusal(script: Path, *arguments: str) -> str:
    """Runs `script`; returns its one-line refusal after checking the exit code and that no traceback was printed."""
    done = subprocess.run(command(script, *arguments), env=environment(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr, done.stderr[-2000:]
    return done.stderr.splitlines()[-1]


def test_training_over_an_earlier_run_is_refused_and_leaves_its_folder_as_it_was(workspace, tmp_path):
    earlier = tmp_path / "out" / "final"
    earlier.mkdir(parents=True)
    (earlier / "config.json").write_text("{}\n")
    message = refusal(
        FINETUNE, "--model_name_or_path", str(workspace / "model"), "--dataset", "kitti2015",
        "--data_root", str(workspace / "kitti"), "--output_dir", str(tmp_path / "out"), "--max_steps", "1",
        "--report_to", "none",
    )  # fmt: skip
    assert message.startswith(f"finetune_kitti.py: error: {tmp_path / 'out'} holds an earlier run (final); ")
    assert "pass --overwrite_output_dir to start afresh" in message
    assert [path.name for path in (tmp_path / "out").iterdir()] == ["final"]
    assert (earlier / "config.json").read_text() == "{}\n"


def test_evaluating_a_missing_data_folder_is_refused_before_anything_is_written(workspace, tmp_path):
    message = refusal(
        EVALUATE, "--model_name_or_path", str(workspace / "model"), "--dataset", "kitti2015",
        "--data_root", str(tmp_path / "no_kitti"), "--output_dir", str(tmp_path / "results"),
    )  # fmt: skip
    assert message == f"evaluate.py: error: kitti2015: data root '{tmp_path / 'no_kitti'}' is not a folder"
    assert not (tmp_path / "results").exists()


def test_evaluating_a_folder_without_a_model_is_refused(workspace, tmp_path):
    message = refusal(
        EVALUATE, "--model_name_or_path", str(workspace / "kitti"), "--dataset", "kitti2015",
        "--data_root", str(workspace / "kitti"), "--output_dir", str(tmp_path / "results"),
    )  # fmt: skip
    assert message.startswith(f"evaluate.py: error: --model_name_or_path {workspace / 'kitti'} is not a model folder")
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("script", [FINETUNE, EVALUATE], ids=["finetune", "evaluate"])
def test_a_malformed_flag_is_one_line_without_the_usage_block(workspace, tmp_path, script):
    done = subprocess.run(
        command(script, "--model_name_or_path", str(workspace / "model"), "--dataset", "kitty",
                "--output_dir", str(tmp_path / "out")),
        env=environment(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 2
    (line,) = done.stderr.splitlines()  # argparse's usage block is not printed before it
    assert line.startswith(f"{script.name}: error: argument --dataset: invalid choice: 'kitty'")
