"""The wheel: built from the tree, it carries the shipped model, and an installed vitas-hf predicts with it by
default, without the checkout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.dataset_writers import write_image
from vitas_hf.predict import SHIPPED_MODEL_NAME

pytestmark = pytest.mark.slow  # builds a wheel and runs vitas-hf predict in a subprocess

ROOT = Path(__file__).resolve().parents[1]
BUILD_INPUTS = ("pyproject.toml", "setup.py", "README.md", "src", "models", "examples/data")


def test_an_installed_wheel_predicts_with_the_shipped_model_by_default(tmp_path):
    source = tmp_path / "source"  # a copy, so that the build writes nothing into the checkout
    source.mkdir()
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
        else:
            shutil.copy2(ROOT / name, source / name)
    wheel_dir = tmp_path / "wheels"
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", wheel_dir, source]
    built = subprocess.run(build, check=True, capture_output=True, text=True)
    assert "BuildBackendWarning" not in built.stdout + built.stderr  # e.g. a data folder setup.py does not name
    (wheel,) = wheel_dir.glob("vitas_hf-*.whl")
    installed = tmp_path / "site"
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        assert f"vitas_hf/models/{SHIPPED_MODEL_NAME}/model.safetensors" in names
        assert all(f"vitas_hf/examples/motorcycle/{name}" in names for name in ("im0.png", "im1.png", "calib.txt"))
        assert not any(name.startswith(("tests/", "models/")) for name in names)
        archive.extractall(installed)  # what `pip install --no-deps --target` does with a pure-Python wheel

    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)
    write_image(tmp_path / "left.png", left)
    write_image(tmp_path / "right.png", np.roll(left, -2, axis=1))
    command = [
        sys.executable,
        "-c",
        "import sys, vitas_hf.cli; print(vitas_hf.__file__); sys.exit(vitas_hf.cli.main())",
    ]
    command += ["predict", "--left", "left.png", "--right", "right.png", "--output", "out", "--num-iterations", "1"]
    environment = {**os.environ, "PYTHONPATH": str(installed), "HF_HUB_OFFLINE": "1"}
    run = subprocess.run(command, cwd=tmp_path, env=environment, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    assert Path(run.stdout.splitlines()[0]).is_relative_to(installed)  # the wheel's package, not the checkout's
    assert (tmp_path / "out" / "left_disp.pfm").is_file() and "1 written, 0 failed" in run.stdout
