"""`vitas-hf predict --submission`: each benchmark's layout and zip for a fake test folder, and test frames missing
refused by name."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.dataset_writers import write_image
from vitas_hf import StereoMatchingPipeline
from vitas_hf.cli import main
from vitas_hf.data import read_image, read_kitti_disparity, read_pfm
from vitas_hf.submission import (
    ETH3D_TEST_SCENES,
    KITTI_TEST_FRAMES,
    MIDDLEBURY_TEST_SCENES,
    IncompleteTestSetError,
    find_test_pairs,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def write_view(path: Path, seed: int, size: tuple[int, int] = (32, 48)) -> Path:
    return write_image(path, np.random.default_rng(seed).integers(0, 256, (*size, 3), dtype=np.uint8))


def fake_test_folder(root: Path, benchmark: str, names: list[str], size: tuple[int, int] = (32, 48)) -> dict:
    """
    A test folder of `benchmark` under `root` holding the views of test frames `names` (KITTI: and an `_11` flow
    frame each); returns the test frames' (left, right) files by name.
    """
    views = {}
    for index, name in enumerate(names):
        if benchmark.startswith("kitti"):
            folders = ("image_2", "image_3") if benchmark == "kitti2015" else ("colored_0", "colored_1")
            for frame in (name, name.replace("_10", "_11")):
                pair = tuple(root / "testing" / folder / f"{frame}.png" for folder in folders)
                views.setdefault(frame, pair)
        else:
            pair = (root / name / "im0.png", root / name / "im1.png")
            (root / name).mkdir(parents=True)
            (root / name / "calib.txt").write_text("ndisp=64\n")
            views[name] = pair
        for view, path in enumerate(views[name]):
            write_view(path, 2 * index + view, size)
        if benchmark.startswith("kitti"):
            for view, path in enumerate(views[name.replace("_10", "_11")]):
                write_view(path, 100 + view, size)
    return {name: views[name] for name in names}


@pytest.mark.parametrize(
    ("benchmark", "frames", "input_folder", "expected"),
    [
        ("kitti2015", ["000000_10", "000001_10"], "", ["disp_0/000000_10.png", "disp_0/000001_10.png"]),
        ("kitti2012", ["000007_10"], "testing", ["disp_0/000007_10.png"]),
        ("middlebury", ["testH/Australia", "testH/Plants"], "testH",
         ["testH/Australia/disp0Mine.pfm", "testH/Australia/timeMine.txt", "testH/Plants/disp0Mine.pfm",
          "testH/Plants/timeMine.txt"]),
        ("eth3d", ["tunnel_1l"], "", ["low_res_two_view/tunnel_1l.pfm", "low_res_two_view/tunnel_1l.txt"]),
    ],
)  # fmt: skip
def test_each_benchmark_gets_exactly_its_layout_and_a_zip_of_it(
    model, model_dir, tmp_path, capsys, benchmark, frames, input_folder, expected
):
    root = tmp_path / "in"
    views = fake_test_folder(root, benchmark, frames)
    output = tmp_path / "submission"
    flags = ["--submission", benchmark, "--input", str(root / input_folder), "--output", str(output)]
    assert main(["predict", "--model", str(model_dir), *flags, "--method-name", "Mine", "--allow-partial"]) == 0
    written = sorted(path.relative_to(output).as_posix() for path in output.rglob("*") if path.is_file())
    assert written == expected  # nothing else: no colour pictures, no _11 frames, no temporary files
    with zipfile.ZipFile(tmp_path / "submission.zip") as archive:
        assert sorted(archive.namelist()) == expected
    assert f"submission: {tmp_path / 'submission.zip'}" in capsys.readouterr().out

    stereo = StereoMatchingPipeline(model=model, device="cpu")
    disparity_files = [output / path for path in expected if not path.endswith(".txt")]
    for (left, right), disparity_file in zip(views.values(), disparity_files, strict=True):
        expected_disparity = stereo((read_image(left), read_image(right)))["predicted_disparity"].numpy()
        if disparity_file.suffix == ".png":
            disparity, valid = read_kitti_disparity(disparity_file)
            assert np.abs(disparity - expected_disparity)[valid].max() <= 1 / 512
        else:
            np.testing.assert_array_equal(read_pfm(disparity_file), expected_disparity)
    for time_file in (output / path for path in expected if path.endswith(".txt")):
        words = time_file.read_text().split()
        seconds = float(words[-1])
        assert seconds > 0 and words[:-1] == (["runtime"] if benchmark == "eth3d" else [])


def test_missing_test_frames_are_refused_by_name(model_dir, tmp_path, capsys):
    root = tmp_path / "in"
    fake_test_folder(root, "kitti2015", ["000000_10", "000001_10"])
    flags = ["--submission", "kitti2015", "--input", str(root), "--output", str(tmp_path / "out")]
    assert main(["predict", "--model", str(model_dir), *flags]) == 2
    error = capsys.readouterr().err
    assert "kitti2015: 198 of the 200 test frames are missing" in error and "000002_10, 000003_10" in error
    assert "--allow-partial" in error and not (tmp_path / "out").exists()
    assert main(["predict", "--model", str(model_dir), *flags[:3], str(tmp_path), *flags[4:]]) == 2  # no test frame
    error = capsys.readouterr().err
    assert "200 of the 200 test frames are missing" in error and "(expected <input>[/testing]/image_2/" in error


@pytest.mark.parametrize(
    ("benchmark", "names"),
    [
        ("kitti2015", [f"{index:06d}_10" for index in range(KITTI_TEST_FRAMES[2015])]),
        ("kitti2012", [f"{index:06d}_10" for index in range(KITTI_TEST_FRAMES[2012])]),
        ("middlebury", [f"test{r}/{scene}" for r in "FQ" for scene in MIDDLEBURY_TEST_SCENES]),
        ("eth3d", list(ETH3D_TEST_SCENES)),
    ],
)
def test_a_full_test_set_is_found_and_one_missing_frame_is_named(tmp_path, benchmark, names):
    views = fake_test_folder(tmp_path, benchmark, names, size=(4, 4))
    assert [pair.name for pair in find_test_pairs(benchmark, tmp_path)] == names
    views[names[-1]][0].unlink()
    with pytest.raises(
        IncompleteTestSetError, match=rf"1 of the {len(names)} test frames are missing .*: {names[-1]} \(--allow"
    ):
        find_test_pairs(benchmark, tmp_path)
    assert len(find_test_pairs(benchmark, tmp_path, allow_partial=True)) == len(names) - 1
