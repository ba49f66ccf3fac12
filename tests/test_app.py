"""The browser app as a person uses it: served on 127.0.0.1 at a free port and driven over HTTP by `gradio_client`
(the real queue and file transfer) on the tiny model; its 3D view's file; its Space folder."""

from __future__ import annotations

import contextlib
import importlib.metadata
import importlib.util
import json
import os
import re
import socket
import struct
from pathlib import Path

import numpy as np
import PIL.Image
import pytest

if importlib.util.find_spec("gradio") is None:  # not imported here: the app imports it in its temporary folder
    pytest.skip("the app needs Gradio (pip install 'vitas-hf[app]')", allow_module_level=True)
gradio_client = pytest.importorskip("gradio_client")
pytestmark = pytest.mark.slow  # serves the app on a port per module and drives it over HTTP: 12 s of the fast loop
GRADIO_VERSION = importlib.metadata.version("gradio")

from vitas_hf import ViTAStereoConfig  # noqa: E402
from vitas_hf.app import EXAMPLE_FILES, MAX_VIEW_POINTS, example_folder, write_points_glb  # noqa: E402
from vitas_hf.camera import read_ply  # noqa: E402
from vitas_hf.data.io import read_kitti_disparity, read_pfm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SPACE = ROOT / "app"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Served:
    """The app served by `running_app` for this file's tests, with what the last test checks after it stops."""

    def __init__(self, model_dir: Path, downloads: Path):
        from vitas_hf.app.interface import running_app

        self.stack = contextlib.ExitStack()
        self.port = free_port()
        self.demo = self.stack.enter_context(running_app(model_dir, host="127.0.0.1", port=self.port))
        self.folder = Path(os.environ["GRADIO_TEMP_DIR"]).parent
        self.client = gradio_client.Client(self.demo.local_url, download_files=str(downloads), verbose=False)

    def predict(self, left=None, right=None, side_by_side=None, calibration=None, **options):
        files = [None if path is None else gradio_client.handle_file(str(path)) for path in
                 (left, right, side_by_side, calibration)]  # fmt: skip
        values = {"focal_length": None, "baseline": None, "num_iterations": "2", "dtype": "float32",
                  "lr_check": True, "max_size": 128} | options  # fmt: skip
        outputs = self.client.predict(
            *files[:3], files[3], None, values["focal_length"], values["baseline"], None, None,
            values["num_iterations"], values["dtype"], values["lr_check"], values["max_size"], api_name="/predict",
        )  # fmt: skip
        return [output["value"] if isinstance(output, dict) else output for output in outputs]  # shown or hidden


@pytest.fixture(scope="module")
def served(model_dir, tmp_path_factory):
    served = Served(model_dir, tmp_path_factory.mktemp("downloads"))
    yield served
    served.stack.close()


@pytest.fixture(scope="module")
def motorcycle() -> dict[str, Path]:
    folder = example_folder()
    assert folder is not None, "the Motorcycle example is missing"
    return dict(zip(("left", "right", "calibration"), (folder / name for name in EXAMPLE_FILES), strict=True))


def test_a_calibrated_pair_gives_disparity_depth_a_ply_and_a_3d_view(served, motorcycle):
    disparity, view, validity, confidence, depth, summary, downloads = served.predict(**motorcycle)
    shown = PIL.Image.open(disparity)
    assert shown.height == 500 and shown.width > 741  # the colour bar beside the 741 x 500 disparity
    assert PIL.Image.open(validity).size == (741, 500) and PIL.Image.open(depth).height == 500
    assert PIL.Image.open(confidence).size == (741, 500) and PIL.Image.open(confidence).mode == "L"
    assert re.fullmatch(r"[\d.]+ s, 2 iterations; camera: .*calib\.txt.*", summary)
    names = sorted(Path(path).name for path in downloads)
    assert names == ["im0.ply", "im0_color.png", "im0_depth.pfm", "im0_disp.pfm", "im0_disp.png"]
    files = {Path(path).name: Path(path) for path in downloads}
    pfm = read_pfm(files["im0_disp.pfm"])
    assert pfm.shape == (500, 741)
    kitti, _ = read_kitti_disparity(files["im0_disp.png"])
    np.testing.assert_allclose(kitti, np.clip(pfm, 0, 65535 / 256), atol=1 / 256)  # KITTI PNG tops out at 256 px
    assert len(read_ply(files["im0.ply"])["x"]) > 0
    document, positions = read_glb(Path(view))
    assert Path(view).suffix == ".glb" and 0 < len(positions) <= MAX_VIEW_POINTS
    assert document["meshes"][0]["primitives"][0]["mode"] == 0  # points
    assert (positions[:, 2] < 0).all()  # in front of the camera, which looks along -z in glTF


def test_a_side_by_side_image_is_split_in_two(served, motorcycle, tmp_path):
    left, right = (np.asarray(PIL.Image.open(motorcycle[view]).convert("RGB")) for view in ("left", "right"))
    path = tmp_path / "pair.png"
    PIL.Image.fromarray(np.concatenate([left, right], axis=1)).save(path)
    disparity, _, validity, _, depth, summary, downloads = served.predict(side_by_side=path, lr_check=False)
    assert PIL.Image.open(disparity).height == 500
    assert validity is None and depth is None  # no check, no camera: both hidden
    assert read_pfm(next(p for p in downloads if p.endswith("_disp.pfm"))).shape == (500, 741)
    assert "camera: none given" in summary


@pytest.mark.parametrize(
    "case, message",
    [
        ("right missing", "the right image is missing"),
        ("sizes differ", "the views differ in size: im0.png is 741x500, small.png is 64x32"),
        ("not an image", "notes.png"),
        ("bad calibration", "calib.txt"),
        ("bad iterations", "Iterations must be auto or a positive whole number, got '0.5'"),
    ],
)
def test_bad_inputs_give_their_one_line_message(served, motorcycle, tmp_path, case, message):
    inputs = {"left": motorcycle["left"], "right": motorcycle["right"]}
    if case == "right missing":
        inputs["right"] = None
    elif case == "sizes differ":
        PIL.Image.new("RGB", (64, 32)).save(tmp_path / "small.png")
        inputs["right"] = tmp_path / "small.png"
    elif case == "not an image":
        (tmp_path / "notes.png").write_text("not an image\n")
        inputs["right"] = tmp_path / "notes.png"
    elif case == "bad calibration":
        (tmp_path / "calib.txt").write_text("cam0=[1 0 0; oops\nbaseline=\n")
        inputs["calibration"] = tmp_path / "calib.txt"
    options = {"num_iterations": "0.5"} if case == "bad iterations" else {}
    with pytest.raises(gradio_client.exceptions.AppError) as error:
        served.predict(**inputs, **options)
    assert message in str(error.value) and "\n" not in str(error.value)
    assert str(served.folder) not in str(error.value)  # files are named by their names, not the server's paths


def test_auto_iterations_stop_by_themselves_and_say_how_many(served, motorcycle, model_dir):
    *_, summary, _ = served.predict(**motorcycle, num_iterations="auto", lr_check=False)
    used = int(re.fullmatch(r"[\d.]+ s, (\d+) iterations; camera: .*", summary).group(1))
    assert 1 <= used <= ViTAStereoConfig.from_pretrained(model_dir).eval_iterations


def test_the_server_stops_and_leaves_nothing_behind(served):
    before = os.environ.get("GRADIO_TEMP_DIR")
    assert before is not None and Path(before).is_relative_to(served.folder)
    served.stack.close()
    assert not served.folder.exists()
    assert os.environ.get("GRADIO_TEMP_DIR") is None
    with socket.socket() as probe:  # the port is free again
        probe.bind(("127.0.0.1", served.port))


def read_glb(path: Path) -> tuple[dict, np.ndarray]:
    """A GLB file's JSON and its first accessor's (N, 3) float32 positions."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    json_length, _ = struct.unpack_from("<II", data, 12)
    document = json.loads(data[20 : 20 + json_length])
    body = 20 + json_length + 8
    count = document["accessors"][0]["count"]
    return document, np.frombuffer(data, np.float32, count * 3, body).reshape(count, 3)


def test_the_glb_holds_the_points_in_gltf_axes_with_their_bounds(tmp_path):
    points = np.array([[0.5, -1.0, 2.0], [1.0, 2.0, 3.0]], dtype=np.float32)
    colors = np.array([[255, 0, 0], [0, 128, 255]], dtype=np.uint8)
    write_points_glb(tmp_path / "p.glb", points, colors)
    document, positions = read_glb(tmp_path / "p.glb")
    np.testing.assert_array_equal(positions, points * [1, -1, -1])
    assert document["accessors"][0]["min"] == [0.5, -2.0, -3.0] and document["accessors"][0]["max"] == [1.0, 1.0, -2.0]
    assert (tmp_path / "p.glb").stat().st_size % 4 == 0


def test_the_space_folder_is_what_a_hugging_face_space_reads():
    header = (SPACE / "README.md").read_text().split("---")[1]
    fields = dict(line.split(": ", 1) for line in header.strip().splitlines())
    assert fields["sdk"] == "gradio" and fields["app_file"] == "app.py"
    assert fields["sdk_version"] == GRADIO_VERSION
    requirements = (SPACE / "requirements.txt").read_text()
    assert f"gradio=={GRADIO_VERSION}" in requirements and "vitas-hf[app]" in requirements
    assert "from vitas_hf.app.interface import launch" in (SPACE / "app.py").read_text()


def test_the_command_refuses_a_model_that_is_not_there_in_one_line(tmp_path, capsys):
    from vitas_hf.commands import main

    assert main(["app", "--model", str(tmp_path / "missing")]) == 2
    error = capsys.readouterr().err
    assert error.startswith("vitas-hf app: error: --model ") and "no such local folder" in error
    assert error.count("\n") == 1
