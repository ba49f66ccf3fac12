"""
The commands under write faults: an output folder that is a file or cannot be written is refused before the model
loads (exit 2, one line); a disk that fills up mid-run stops the run with one line and exit 1, leaving no file under
a final name that is not complete and no pair half-written; runs side by side keep each other's temporary files; a
killed video run leaves no movie under its final name, and `--skip-existing` resumes it at the first frame missing.

Tests run as root, which writes into read-only folders: a folder that cannot be written is simulated by a probe that
fails, a full disk by a writer that raises `ENOSPC`.
"""

from __future__ import annotations

import builtins
import errno
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers.dataset_writers import write_image
from vitas_hf import outputs, predict, video
from vitas_hf.cli import main
from vitas_hf.data import io
from vitas_hf.data.io import partial_path, remove_partial_files

HEIGHT, WIDTH = 32, 48


def write_view(path: Path, seed: int) -> Path:
    return write_image(path, np.random.default_rng(seed).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8))


@pytest.fixture
def pairs(tmp_path) -> tuple[Path, Path]:
    """Folders `left/` and `right/` of three pairs, a, b and c."""
    for name, seed in zip("abc", range(3), strict=True):
        write_view(tmp_path / "left" / f"{name}.png", seed)
        write_view(tmp_path / "right" / f"{name}.png", seed + 10)
    return tmp_path / "left", tmp_path / "right"


@pytest.fixture
def calibration(tmp_path) -> Path:
    path = tmp_path / "calib.txt"
    path.write_text(
        f"cam0=[60 0 23.5; 0 60 15.5; 0 0 1]\ncam1=[60 0 23.5; 0 60 15.5; 0 0 1]\ndoffs=0\nbaseline=100\n"
        f"width={WIDTH}\nheight={HEIGHT}\n"
    )
    return path


def no_model_load(*args, **kwargs):
    raise AssertionError("the model was loaded before the refusal")


def full_disk_after(monkeypatch, files: int) -> None:
    """`open(..., "wb")` in vitas_hf.data.io (PFM, KITTI PNG, images) raises ENOSPC after `files` files."""
    opened = []

    def open_or_fail(path, mode="r", *args, **kwargs):
        if "w" in mode:
            opened.append(path)
            if len(opened) > files:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return builtins.open(path, mode, *args, **kwargs)

    monkeypatch.setattr(io, "open", open_or_fail, raising=False)


def final_files(folder: Path) -> list[str]:
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*") if path.is_file())


def one_line_error(err: str, prefix: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith(prefix)]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("command", ["predict", "rectify"])
def test_an_output_below_a_file_is_refused_before_the_model_loads(
    command, model_dir, pairs, calibration, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr("vitas_hf.commands.predict.load_pipeline", no_model_load)
    (tmp_path / "taken").write_text("a file")
    flags = ["--left", str(pairs[0]), "--right", str(pairs[1]), "--output", str(tmp_path / "taken" / "out")]
    extra = ["--model", str(model_dir)] if command == "predict" else ["--calibration", str(calibration)]
    assert main([command, *extra, *flags]) == 2
    line = one_line_error(capsys.readouterr().err, f"vitas-hf {command}: error: ")
    assert line.endswith(
        f"cannot write into {tmp_path / 'taken' / 'out'}: not a folder ({tmp_path / 'taken'} is a file)"
    )


def test_rectify_into_an_existing_file_is_one_line(pairs, calibration, tmp_path, capsys):
    (tmp_path / "taken").write_text("a file")
    flags = ["--left", str(pairs[0]), "--right", str(pairs[1]), "--output", str(tmp_path / "taken")]
    assert main(["rectify", "--calibration", str(calibration), *flags]) == 2
    one_line_error(capsys.readouterr().err, "vitas-hf rectify: error: ")
    assert (tmp_path / "taken").read_text() == "a file"


@pytest.mark.parametrize("command", ["predict", "rectify", "export"])
def test_a_folder_that_cannot_be_written_is_refused_before_the_model_loads(
    command, model_dir, pairs, calibration, tmp_path, monkeypatch, capsys
):
    def read_only(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(outputs.tempfile, "mkstemp", read_only)
    monkeypatch.setattr("vitas_hf.commands.predict.load_pipeline", no_model_load)
    monkeypatch.setattr("vitas_hf.commands.export.ViTAStereoModel.from_pretrained", no_model_load)
    output = tmp_path / "out"
    argv = {
        "predict": ["predict", "--model", str(model_dir), "--left", str(pairs[0]), "--right", str(pairs[1])],
        "rectify": ["rectify", "--calibration", str(calibration), "--left", str(pairs[0]), "--right", str(pairs[1])],
        "export": ["export", "--model", str(model_dir), "--format", "torch-export"],
    }[command]
    assert main([*argv, "--output", str(output / "x.pt2" if command == "export" else output)]) == 2
    line = one_line_error(capsys.readouterr().err, f"vitas-hf {command}: error: ")
    assert line.endswith(f"cannot write into {tmp_path}: Permission denied")
    assert not output.exists()


def test_predict_onto_a_full_disk_stops_with_one_line_and_no_half_pair(
    model_dir, pairs, tmp_path, monkeypatch, capsys
):
    output = tmp_path / "out"
    full_disk_after(monkeypatch, files=3)  # a's KITTI PNG and PFM, b's KITTI PNG written; b's PFM fails
    flags = ["--left", str(pairs[0]), "--right", str(pairs[1]), "--output", str(output), "--num-iterations", "1"]
    assert main(["predict", "--model", str(model_dir), *flags]) == 1
    err = capsys.readouterr().err
    assert f"failed b: cannot write {output / 'b_disp.pfm'}: No space left on device; stopped, 2 pair(s)" in err
    assert "Traceback" not in err
    assert final_files(output) == ["a_color.png", "a_disp.pfm", "a_disp.png"]  # b's colour PNG removed again


def test_rectify_onto_a_full_disk_or_an_image_it_cannot_encode_exits_1(
    pairs, calibration, tmp_path, monkeypatch, capsys
):
    output = tmp_path / "out"
    flags = ["--calibration", str(calibration), "--left", str(pairs[0]), "--right", str(pairs[1])]
    full_disk_after(monkeypatch, files=3)  # a's two views, then b's right view fails
    assert main(["rectify", *flags, "--output", str(output)]) == 1
    err = capsys.readouterr().err
    assert f"failed: cannot write {output / 'right' / 'b.png'}: No space left on device; stopped" in err
    assert final_files(output) == ["left/a.png", "right/a.png"]  # no calibration, no half pair
    monkeypatch.undo()

    monkeypatch.setattr(io.cv2, "imencode", lambda *args: (False, None))  # what cv2.imwrite ignored
    assert main(["rectify", *flags, "--output", str(tmp_path / "other")]) == 1
    assert "cannot write" in capsys.readouterr().err and final_files(tmp_path / "other") == []


def test_only_the_temporary_files_of_processes_that_no_longer_run_are_removed(tmp_path):
    target = tmp_path / "a_disp.pfm"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    finished = subprocess.Popen([sys.executable, "-c", "pass"])
    finished.wait()
    try:
        running = partial_path(target, sleeper.pid)  # another run, writing beside this one
        dead = partial_path(target, finished.pid)  # a killed run's
        unnamed = tmp_path / ".a_disp.partial-x.pfm"
        for path in (running, dead, unnamed):
            path.write_bytes(b"half")
        remove_partial_files(target)
        assert running.exists() and not dead.exists() and not unnamed.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def write_video(path: Path, count: int, shift: int = 0) -> Path:
    rng = np.random.default_rng(5)
    frames = [np.roll(rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8), -shift, 1) for _ in range(count)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5, (WIDTH, HEIGHT))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def movie_frames(path: Path) -> list[np.ndarray]:
    capture, frames = cv2.VideoCapture(str(path)), []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def test_a_broken_off_video_run_leaves_no_movie_and_skip_existing_resumes_it(model_dir, tmp_path, monkeypatch, capsys):
    left, right = write_video(tmp_path / "left.mp4", 4), write_video(tmp_path / "right.mp4", 4, shift=2)
    flags = ["predict", "--model", str(model_dir), "--left-video", str(left), "--right-video", str(right)]
    flags += ["--num-iterations", "1", "--no-pair-check", "--batch-size", "2"]
    assert main([*flags, "--output", str(tmp_path / "whole")]) == 0  # the unbroken run, for comparison

    write_outputs, frames_written = predict.write_outputs, []

    def disk_full_at_the_third_frame(result, paths, camera):
        if len(frames_written) == 2:
            raise OSError(f"cannot write {paths['color']}: No space left on device")
        frames_written.append(paths["color"].name)
        write_outputs(result, paths, camera)

    monkeypatch.setattr(video, "write_outputs", disk_full_at_the_third_frame)
    output = tmp_path / "out"
    assert main([*flags, "--output", str(output)]) == 1
    assert "No space left on device" in capsys.readouterr().err
    assert not (output / "disparity.mp4").exists() and not list(output.glob(".disparity*"))
    monkeypatch.undo()

    calls = []
    monkeypatch.setattr(
        video, "write_outputs", lambda *args: calls.append(args[1]["color"].name) or write_outputs(*args)
    )
    assert main([*flags, "--output", str(output), "--skip-existing"]) == 0
    assert "resuming at frame 2 of 4" in capsys.readouterr().out
    assert calls == ["left_000002_color.png", "left_000003_color.png"]  # only the frames that were missing
    resumed, whole = movie_frames(output / "disparity.mp4"), movie_frames(tmp_path / "whole" / "disparity.mp4")
    assert len(resumed) == len(whole) == 4
    for ours, theirs in zip(resumed, whole, strict=True):
        np.testing.assert_array_equal(ours, theirs)
