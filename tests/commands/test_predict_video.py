"""`vitas-hf predict` on stereo video: two videos or one side-by-side, per-frame outputs and one movie."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.commands.test_predict_camera import HEIGHT, WIDTH, predict
from vitas_hf.data import read_image, read_pfm
from vitas_hf.video import StereoVideo
from vitas_hf.visualization import colorize_disparity


def write_video(path: Path, frames: list[np.ndarray]) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5, frames[0].shape[1::-1])
    for frame in frames:
        writer.write(frame[..., ::-1])
    writer.release()
    return path


def test_video_pairs_stream_to_per_frame_outputs_and_one_movie(model_dir, tmp_path, capsys):
    rng = np.random.default_rng(1)
    lefts = [rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for _ in range(3)]
    left = write_video(tmp_path / "left.mp4", lefts)
    right = write_video(tmp_path / "right.mp4", [np.roll(frame, -2, 1) for frame in lefts])
    output = tmp_path / "out"
    flags = ("--left-video", left, "--right-video", right, "--output", output, "--batch-size", 2)
    assert predict(model_dir, *flags, "--no-pair-check") == 0
    assert sorted(path.name for path in output.glob("*_disp.pfm")) == [f"left_00000{i}_disp.pfm" for i in range(3)]
    movie = cv2.VideoCapture(str(output / "disparity.mp4"))
    assert movie.get(cv2.CAP_PROP_FRAME_COUNT) == 3 and movie.get(cv2.CAP_PROP_FRAME_WIDTH) == WIDTH
    movie.release()
    assert "3 of 3 frames written" in capsys.readouterr().out
    first_batch = np.concatenate([read_pfm(output / f"left_00000{i}_disp.pfm").ravel() for i in range(2)])
    scale = np.percentile(first_batch[first_batch > 0], 99)  # the whole video's colour scale, from its first batch
    expected = colorize_disparity(read_pfm(output / "left_000002_disp.pfm"), scale)
    np.testing.assert_array_equal(read_image(output / "left_000002_color.png"), np.asarray(expected))

    side_by_side = write_video(tmp_path / "both.mp4", [np.concatenate([frame, frame], 1) for frame in lefts[:2]])
    assert predict(model_dir, "--side-by-side", side_by_side, "--output", tmp_path / "sbs", "--no-pair-check") == 0
    assert read_pfm(tmp_path / "sbs" / "both_000001_disp.pfm").shape == (HEIGHT, WIDTH)

    short = write_video(tmp_path / "short.mp4", lefts[:2])
    capsys.readouterr()
    assert predict(model_dir, "--left-video", left, "--right-video", short, "--output", tmp_path / "bad") == 2
    assert "left.mp4 has 3 frames but" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert predict(model_dir, *flags) == 2  # outputs exist
    assert "refusing to overwrite" in capsys.readouterr().err


def test_videos_of_other_sizes_or_unreadable_ones_are_refused(tmp_path):
    frames = [np.zeros((HEIGHT, WIDTH, 3), np.uint8)] * 2
    left = write_video(tmp_path / "left.mp4", frames)
    small = write_video(tmp_path / "small.mp4", [frame[:16, :24] for frame in frames])
    with pytest.raises(ValueError, match=r"left.mp4 is 48x32 but .*small.mp4 is 24x16$"):
        StereoVideo(left, small)
    side_by_side = write_video(tmp_path / "both.mp4", [np.zeros((HEIGHT, 50, 3), np.uint8)] * 2)
    assert StereoVideo(side_by_side).size == (25, HEIGHT)
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    with pytest.raises(ValueError, match=r"broken.mp4: not a readable video"):
        StereoVideo(tmp_path / "broken.mp4", left)


def test_a_warm_started_auto_video_starts_each_frame_from_the_one_before(model_dir, tmp_path, capsys):
    """`--warm-start --num-iterations auto`: frames one at a time, the second and third started warm (a static
    scene: no scene cut), the iterations in the summary; `--warm-start` without video is refused in one line."""
    rng = np.random.default_rng(2)
    frame = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    left = write_video(tmp_path / "left.mp4", [frame] * 3)
    right = write_video(tmp_path / "right.mp4", [np.roll(frame, -2, 1)] * 3)
    flags = ("--left-video", left, "--right-video", right, "--no-pair-check", "--num-iterations", "auto")
    warm = ("--warm-start", "--batch-size", 2, "--scene-cut", 1e6)  # the tiny random model's updates are large
    assert predict(model_dir, *flags, *warm, "--output", tmp_path / "warm") == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "3 of 3 frames written" in line and "iterations per frame" in line
    assert "2 frames started warm, 0 scene change(s) started cold" in line
    assert len(list((tmp_path / "warm").glob("*_disp.pfm"))) == 3
    assert predict(model_dir, *flags, "--warm-start", "--scene-cut", 1e-6, "--output", tmp_path / "cuts") == 0
    assert "0 frames started warm, 2 scene change(s) started cold" in capsys.readouterr().out

    assert predict(model_dir, *flags, "--output", tmp_path / "cold") == 0
    assert "started warm" not in capsys.readouterr().out
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), frame)
    assert predict(model_dir, "--left", image, "--right", image, "--warm-start", "--output", tmp_path / "no") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--warm-start is for video input" in err and not (tmp_path / "no").exists()
