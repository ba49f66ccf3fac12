"""
Benchmark submissions (`vitas-hf predict --submission NAME`): the test pairs each benchmark's server scores, found in
its published test folder, and the files it takes, in its layout, zipped.

| `--submission` | `--input`                                                   | writes (under `--output`)                                    |
|----------------|-------------------------------------------------------------|--------------------------------------------------------------|
| `kitti2015`    | `testing/` (`image_2/`, `image_3/`), or the folder above it | `disp_0/<frame>_10.png` (16-bit, disparity x 256), 200 frames |
| `kitti2012`    | `testing/` (`colored_0/`, `colored_1/`), or above it        | `disp_0/<frame>_10.png`, 195 frames                           |
| `middlebury`   | `MiddEval3/` (its `test{F,H,Q}/`) or one `test<R>/` folder  | `test<R>/<scene>/disp0<METHOD>.pfm`, `time<METHOD>.txt` (s), 15 scenes per resolution |
| `eth3d`        | `two_view_test/` (`<scene>/im0.png`, `im1.png`)             | `low_res_two_view/<scene>.pfm`, `<scene>.txt` (`runtime <s>`), 20 scenes |

Nothing else is written, and `<output>.zip` holds exactly these files (the archive to upload).
"""

from __future__ import annotations

import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data.io import write_atomically, write_kitti_disparity, write_pfm
from .data.views import KITTI_FOLDERS
from .errors import ImagePairingError, IncompleteTestSetError, UsageError
from .outputs import listing, write_files
from .pairs import StereoPairFiles, pair_folders, scene_pairs

KITTI_TEST_FRAMES = {2015: 200, 2012: 195}
"""Test frames of the KITTI stereo benchmarks, `000000_10` to `000199_10` (2015) or `000194_10` (2012)."""
MIDDLEBURY_TEST_SCENES = (
    "Australia", "AustraliaP", "Bicycle2", "Classroom2", "Classroom2E", "Computer", "Crusade", "CrusadeP", "Djembe",
    "DjembeL", "Hoops", "Livingroom", "Newkuba", "Plants", "Staircase",
)  # fmt: skip
"""The 15 scenes of the Middlebury v3 (MiddEval3) test set, at each resolution (`testF`, `testH`, `testQ`)."""
MIDDLEBURY_RESOLUTIONS = ("F", "H", "Q")
ETH3D_TEST_SCENES = (
    "lakeside_1l", "lakeside_1s", "sand_box_1l", "sand_box_1s", "storage_room_1l", "storage_room_1s",
    "storage_room_2_1l", "storage_room_2_1s", "storage_room_2_2l", "storage_room_2_2s", "storage_room_2l",
    "storage_room_2s", "storage_room_3l", "storage_room_3s", "tunnel_1l", "tunnel_1s", "tunnel_2l", "tunnel_2s",
    "tunnel_3l", "tunnel_3s",
)  # fmt: skip
"""The 20 scenes of the ETH3D low-resolution two-view test set."""
TEST_LAYOUTS = {
    "kitti2015": "<input>[/testing]/image_2/<frame>_10.png and image_3/",
    "kitti2012": "<input>[/testing]/colored_0/<frame>_10.png and colored_1/",
    "middlebury": "<input>/test{F,H,Q}/<scene>/im0.png and im1.png, or <input> = test<R>/",
    "eth3d": "<input>/<scene>/im0.png and im1.png (ETH3D's two_view_test/)",
}
"""Where each benchmark's test pairs are looked for, for the message when none is found."""
METHOD_NAME = re.compile(r"[A-Za-z0-9_-]+")


def _kitti_pairs(year: int) -> Callable[[Path], dict[str, StereoPairFiles]]:
    def find(folder: Path) -> dict[str, StereoPairFiles]:
        testing = folder / "testing" if (folder / "testing").is_dir() else folder
        left, right = (testing / view for view in KITTI_FOLDERS[year][:2])
        if not left.is_dir():
            return {}
        pairs = pair_folders(left, right)  # every left view needs its right view
        return {pair.name: pair for pair in pairs if pair.name.endswith("_10")}  # not the _11 flow frames

    return find


def _middlebury_pairs(folder: Path) -> dict[str, StereoPairFiles]:
    if re.fullmatch(r"test[FHQ]", folder.name):
        return scene_pairs(folder, f"{folder.name}/")
    pairs = {}
    for resolution in MIDDLEBURY_RESOLUTIONS:
        pairs |= scene_pairs(folder / f"test{resolution}", f"test{resolution}/")
    return pairs


def _middlebury_frames(found: dict[str, StereoPairFiles]) -> list[str]:
    """Every scene at each resolution found (all of `testF` when none is)."""
    resolutions = sorted({name.split("/")[0] for name in found}) or ["testF"]
    return [f"{resolution}/{scene}" for resolution in resolutions for scene in MIDDLEBURY_TEST_SCENES]


@dataclass(frozen=True)
class Benchmark:
    """
    One benchmark's test set and submission layout.

    Args:
        name: the `--submission` value.
        find: the test pairs under an input folder, by frame name.
        frames: the frame names of the full test set, given those found.
        files: a frame's output files by kind (`"disparity"`, `"time"`), from its name, the output folder and the
            method name.
        time_text: the time file's text from the seconds the frame took (None: the benchmark takes no time file).
    """

    name: str
    find: Callable[[Path], dict[str, StereoPairFiles]]
    frames: Callable[[dict[str, StereoPairFiles]], list[str]]
    files: Callable[[str, Path, str], dict[str, Path]]
    time_text: Callable[[float], str] | None = None


BENCHMARKS = {
    f"kitti{year}": Benchmark(
        f"kitti{year}",
        _kitti_pairs(year),
        lambda found, count=count: [f"{index:06d}_10" for index in range(count)],
        lambda name, output, method: {"disparity": output / "disp_0" / f"{name}.png"},
    )
    for year, count in KITTI_TEST_FRAMES.items()
} | {
    "middlebury": Benchmark(
        "middlebury",
        _middlebury_pairs,
        _middlebury_frames,
        lambda name, output, method: {
            "disparity": output / name / f"disp0{method}.pfm",
            "time": output / name / f"time{method}.txt",
        },
        lambda seconds: f"{seconds:.4f}\n",
    ),
    "eth3d": Benchmark(
        "eth3d",
        scene_pairs,
        lambda found: list(ETH3D_TEST_SCENES),
        lambda name, output, method: {
            "disparity": output / "low_res_two_view" / f"{name}.pfm",
            "time": output / "low_res_two_view" / f"{name}.txt",
        },
        lambda seconds: f"runtime {seconds:.4f}\n",
    ),
}
"""`--submission` name -> [`Benchmark`]."""


def find_test_pairs(benchmark: str, folder: Path, allow_partial: bool = False) -> list[StereoPairFiles]:
    """
    The test pairs of `benchmark` in `folder`, in the test set's order.

    Raises:
        IncompleteTestSetError: test frames are missing (named), unless `allow_partial` and at least one is found.
        ValueError: `folder` is not a folder, or an image lacks its other view.
    """
    if not folder.is_dir():
        raise ImagePairingError(f"--input {folder} is not a folder")
    found = BENCHMARKS[benchmark].find(folder)
    frames = BENCHMARKS[benchmark].frames(found)
    missing = [frame for frame in frames if frame not in found]
    if missing and (not allow_partial or len(missing) == len(frames)):
        hint = f" (expected {TEST_LAYOUTS[benchmark]})" if len(missing) == len(frames) else ""
        hint = hint or " (--allow-partial writes the others)"
        raise IncompleteTestSetError(
            f"{benchmark}: {len(missing)} of the {len(frames)} test frames are missing in {folder}: {listing(missing)}{hint}"
        )
    return [found[frame] for frame in frames if frame in found]


def check_method_name(method: str) -> None:
    if not METHOD_NAME.fullmatch(method):
        raise UsageError(f"--method-name {method!r}: use letters, digits, '_' and '-' only (it is part of file names)")


def submission_files(benchmark: str, name: str, output: Path, method: str) -> dict[str, Path]:
    """The files `benchmark` takes for test frame `name`, by kind."""
    return BENCHMARKS[benchmark].files(name, output, method)


def write_submission_files(benchmark: str, disparity: np.ndarray, seconds: float, paths: dict[str, Path]) -> None:
    """Writes one frame's disparity (`.png`: KITTI 16-bit; `.pfm`) and, where the benchmark takes one, its time."""
    target = paths["disparity"]
    write = write_kitti_disparity if target.suffix == ".png" else write_pfm
    writers = {target: lambda path: write(path, disparity)}
    time_text = BENCHMARKS[benchmark].time_text
    if time_text is not None:
        writers[paths["time"]] = lambda path: path.write_text(time_text(seconds))
    write_files(writers)


def write_submission_zip(output: Path, paths: list[Path]) -> Path:
    """`<output>.zip` holding exactly `paths`, by their paths below `output` (written whole, then renamed)."""
    archive = output.with_name(output.name + ".zip")

    def write(path: Path) -> None:
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as bundle:
            for file in sorted(paths):
                bundle.write(file, file.relative_to(output).as_posix())

    write_atomically(archive, write)
    return archive


__all__ = [
    "BENCHMARKS",
    "ETH3D_TEST_SCENES",
    "KITTI_TEST_FRAMES",
    "MIDDLEBURY_TEST_SCENES",
    "Benchmark",
    "IncompleteTestSetError",
    "check_method_name",
    "submission_files",
    "find_test_pairs",
    "write_submission_files",
    "write_submission_zip",
]
