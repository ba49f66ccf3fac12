"""Fixtures shared by the test files (the tiny model, Accelerate's process-wide state, one torch thread), and the order
the test files run in. Tests that start subprocesses or export the model are marked `slow` where they are written
(`@pytest.mark.slow`, or `pytestmark` for a whole file, each with its reason); `pytest -m "not slow"` leaves them out."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from accelerate import Accelerator
from accelerate.state import AcceleratorState, GradientState

from tests.helpers import tiny_model
from vitas_hf import ViTAStereoModel, hardware


def pytest_configure(config: pytest.Config) -> None:
    """
    Under pytest-xdist, each worker computes with its share of the CPU cores (and hands that to the subprocesses it
    starts, through `OMP_NUM_THREADS`): PyTorch's default of one thread per core in every worker oversubscribes the
    cores, and its OpenMP threads then wait on each other. On a 2-core CPU two workers of 2 threads each took 2.4x as
    long as two workers of 1 thread (the tiny model, 256 x 512, both at once).
    """
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        threads = max(1, torch.get_num_threads() // workers)  # PyTorch starts with one thread per core
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--device",
        default=os.environ.get("VITAS_TEST_DEVICE", "cpu"),
        help="torch device for tests/test_device.py (default: $VITAS_TEST_DEVICE, else cpu), e.g. cuda",
    )


@pytest.fixture(scope="session")
def device(request) -> torch.device:
    """The device the device tests run on (`--device` / `VITAS_TEST_DEVICE`); skipped where it is absent."""
    device = torch.device(request.config.getoption("--device"))
    if device.type == "cuda" and not torch.cuda.is_available():
        pytest.skip(f"--device {device}: this machine has no CUDA device")
    if device.type == "cuda":  # parity on GPU: TF32 would move float32 results by about 1e-3 relative
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return device


LONGEST_FIRST = (
    "test_export.py",
    "test_finetune_script.py",
    "test_export_released_layout.py",
    "test_speed_memory.py",
    "test_backends.py",
    "test_export_cli.py",
    "test_modeling.py",
)
"""The test files that take longest (in that order, as measured on a 2-core AVX2 CPU), collected first: the test
command's workers (`pytest -n auto --dist loadfile --no-loadscope-reorder`) take whole files in collection order as
they become free, so the long files start at once and the short ones fill in around them."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Moves the files of [`LONGEST_FIRST`] to the front, matched by file name wherever they are under `tests/`;
    refuses a name that no test file has (a renamed file would otherwise silently lose its place)."""
    tests = Path(__file__).parent
    missing = [name for name in LONGEST_FIRST if next(tests.rglob(name), None) is None]
    if missing:
        raise pytest.UsageError(f"tests/conftest.py:LONGEST_FIRST names no test file: {', '.join(missing)}")
    rank = {name: index for index, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture(scope="module")
def model() -> ViTAStereoModel:
    """The tiny random-init model of seed 0, in eval mode, shared by a test file (tests must not change it)."""
    return tiny_model(seed=0)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory, model) -> Path:
    """[`model`] saved with `save_pretrained` in a folder of its own, for the command-line tests."""
    path = tmp_path_factory.mktemp("model")
    model.save_pretrained(path)
    return path


@pytest.fixture(params=[False, True], ids=["float32-convs", "native-bf16"])
def native_bfloat16(request, monkeypatch) -> bool:
    """
    Runs a test with native bfloat16 taken as absent (the float32 fallback routes, on any CPU) and as present (oneDNN's
    bfloat16 kernels, skipped where this CPU's oneDNN has no bfloat16; on AVX-512 without BF16 they run converted).
    """
    if request.param and not hardware.onednn_bfloat16():
        pytest.skip(f"this CPU ({torch.backends.cpu.get_cpu_capability()}) has no oneDNN bfloat16 kernels")
    monkeypatch.setattr(hardware, "onednn_bfloat16", lambda: request.param)
    monkeypatch.setattr(hardware, "cpu_native_bfloat16", lambda: request.param)
    return request.param


@pytest.fixture(params=[torch.float32, torch.bfloat16], ids=["auto-float32", "auto-bfloat16"])
def auto_dtype(request, monkeypatch) -> torch.dtype:
    """
    Runs a test with `dtype="auto"` resolving to float32 (a CPU without native bfloat16) and to bfloat16 (AMX,
    AVX-512 BF16, CUDA), whatever this machine has: the defaults users get on either kind of machine.
    """
    monkeypatch.setattr(hardware, "auto_dtype", lambda device: (request.param, "as the test sets it"))
    return request.param


@pytest.fixture
def one_thread():
    """One torch thread, as the multi-process tests run: on a busy machine more threads are many times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def fresh_accelerate_state():
    """Accelerate's process-wide state, reset around a test that builds its own Accelerator."""
    AcceleratorState._reset_state(True)
    GradientState._reset_state()
    yield
    AcceleratorState._reset_state(True)
    GradientState._reset_state()


@pytest.fixture
def accelerator(fresh_accelerate_state) -> Accelerator:
    return Accelerator(cpu=True)
