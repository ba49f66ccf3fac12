"""Calibration files: every format parses to the same rig; bad files are one-line errors naming file and key."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vitas_hf.camera import CalibrationError, RectifiedCalibration, StereoRectifier, read_calibration

MOTORCYCLE = Path(__file__).resolve().parents[2] / "examples" / "data" / "motorcycle"


def write_formats(folder: Path, focal: float, cx: float, cy: float, baseline_m: float, size=(1242, 375)) -> list[Path]:
    """The same rectified rig as an OpenCV YAML / XML / JSON file (T in mm), KITTI raw and benchmark, Middlebury."""
    matrix = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1]])
    paths = []
    for suffix in ("yaml", "xml", "json"):
        storage = cv2.FileStorage(str(folder / f"stereo.{suffix}"), cv2.FILE_STORAGE_WRITE)
        for key, value in (("K1", matrix), ("D1", np.zeros((1, 5))), ("M2", matrix), ("D2", np.zeros((1, 5)))):
            storage.write(key, value)
        storage.write("R", np.eye(3))
        storage.write("T", np.array([[-baseline_m * 1000], [0], [0]]))
        storage.write("image_size", np.array([size], dtype=np.float64))
        storage.write("baseline_unit", "mm")
        storage.release()
        paths.append(folder / f"stereo.{suffix}")
    projections = [np.c_[matrix, [0, 0, 0]], np.c_[matrix, [-focal * baseline_m, 0, 0]]]
    flat = [" ".join(f"{value:.12e}" for value in projection.ravel()) for projection in projections]
    (folder / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
        f"S_rect_02: {size[0]:.6e} {size[1]:.6e}\nR_rect_02: 1 0 0 0 1 0 0 0 1\nP_rect_02: {flat[0]}\n"
        f"S_rect_03: {size[0]:.6e} {size[1]:.6e}\nP_rect_03: {flat[1]}\n"
    )
    (folder / "000000.txt").write_text(f"P0: {flat[0]}\nP1: {flat[1]}\nP2: {flat[0]}\nP3: {flat[1]}\n")
    (folder / "calib.txt").write_text(
        f"cam0=[{focal} 0 {cx}; 0 {focal} {cy}; 0 0 1]\ncam1=[{focal} 0 {cx}; 0 {focal} {cy}; 0 0 1]\n"
        f"doffs=0\nbaseline={baseline_m * 1000}\nwidth={size[0]}\nheight={size[1]}\nndisp=192\n"
    )
    return [*paths, folder / "calib_cam_to_cam.txt", folder / "000000.txt", folder / "calib.txt"]


def test_every_format_parses_to_the_same_rig(tmp_path):
    paths = write_formats(tmp_path, 721.5377, 609.5593, 172.854, 0.5327)
    cameras = [StereoRectifier(read_calibration(path)).rectified_calibration((1242, 375)) for path in paths]
    expected = RectifiedCalibration(721.5377, 609.5593, 172.854, 0.5327, 0.0, (1242, 375))
    for path, camera in zip(paths, cameras, strict=True):
        assert camera.image_size == expected.image_size, path.name
        np.testing.assert_allclose(
            [camera.focal_length, camera.cx, camera.cy, camera.baseline, camera.doffs],
            [expected.focal_length, expected.cx, expected.cy, expected.baseline, expected.doffs],
            rtol=1e-9, atol=1e-9, err_msg=path.name,
        )  # fmt: skip


def test_the_motorcycle_calibration_is_middlebury_scaled_to_the_example():
    camera = StereoRectifier(read_calibration(MOTORCYCLE / "calib.txt")).rectified_calibration((741, 500))
    scale = 741 / 2964
    assert camera.focal_length == pytest.approx(3979.911 * scale)
    assert (camera.cx, camera.cy) == pytest.approx((1244.772 * scale, 1019.507 * scale))
    assert camera.doffs == pytest.approx(124.343 * scale) and camera.baseline == pytest.approx(0.193001)


@pytest.mark.parametrize(
    ("replace", "message"),
    [
        (("T", np.zeros((3, 1))), r"stereo.yaml: T is zero: the two cameras have no baseline"),
        (("R", np.diag([1.0, 1.0, 0.0])), r"stereo.yaml: R is not a rotation \(det 0"),
        (("K1", None), r"stereo.yaml: no K1, M1 or cameraMatrix1 entry"),
        (("T", np.zeros((2, 1)) + 1), r"stereo.yaml: T must have 3 values, got 2"),
        (("T", np.array([[100.0], [0], [0]])), r"stereo.yaml: T\[0\] > 0 puts the right camera to the left"),
        (("D1", np.zeros(3)), r"stereo.yaml: D1 has 3 coefficients; OpenCV's distortion models have 4, 5, 8, 12"),
    ],
)
def test_bad_opencv_files_are_one_line_errors_naming_file_and_key(tmp_path, replace, message):
    key, value = replace
    storage = cv2.FileStorage(str(tmp_path / "stereo.yaml"), cv2.FILE_STORAGE_WRITE)
    entries = {"K1": np.eye(3) * [[500], [500], [1]], "D1": np.zeros(5), "K2": np.eye(3) * [[500], [500], [1]]}
    entries |= {"D2": np.zeros(5), "R": np.eye(3), "T": np.array([[-60.0], [0], [0]]), key: value}
    for name, entry in entries.items():
        if entry is not None:
            storage.write(name, entry)
    storage.release()
    with pytest.raises(CalibrationError, match=message) as error:
        read_calibration(tmp_path / "stereo.yaml", baseline_unit="mm")
    assert "\n" not in str(error.value)


def test_missing_unit_missing_key_and_unknown_format(tmp_path):
    write_formats(tmp_path, 500, 320, 240, 0.1)
    text = (tmp_path / "stereo.yaml").read_text().replace("baseline_unit: mm", "")
    (tmp_path / "no_unit.yaml").write_text(text)
    with pytest.raises(CalibrationError, match=r"no_unit.yaml: the unit of T is not stated; pass --baseline-unit"):
        read_calibration(tmp_path / "no_unit.yaml")
    assert read_calibration(tmp_path / "no_unit.yaml", baseline_unit="mm").translation[0] == pytest.approx(-0.1)
    (tmp_path / "000001.txt").write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match=r"000001.txt: no P3 entry"):
        read_calibration(tmp_path / "000001.txt")
    (tmp_path / "bad.txt").write_text("cam0=[500 0 320; 0 500 x; 0 0 1]\n")
    with pytest.raises(CalibrationError, match=r"bad.txt: cam0 is malformed"):
        read_calibration(tmp_path / "bad.txt")
    (tmp_path / "notes.txt").write_text("hello\n")
    with pytest.raises(CalibrationError, match=r"notes.txt: not a known calibration format"):
        read_calibration(tmp_path / "notes.txt")
    (tmp_path / "camera.json").write_text(json.dumps({"focal_length": 500, "cx": 1}))
    with pytest.raises(CalibrationError, match=r"camera.json: no cy entry"):
        read_calibration(tmp_path / "camera.json")


# The formats camera owners have, each written as its tool writes it, against the equivalent OpenCV YAML ------------

SIZE = (640, 480)


@pytest.fixture(scope="module")
def raw_rig():
    """
    An unrectified rig (12 cm, turned by about 1 degree, lens distortion with k3 = 0 so Kalibr's radtan holds it;
    1e-05 is written so by yaml-cpp and Python, and read as a string by PyYAML).
    """
    k1 = np.array([[612.5, 0, 318.25], [0, 611.75, 242.5], [0, 0, 1]])
    k2 = np.array([[608.0, 0, 324.5], [0, 607.25, 236.75], [0, 0, 1]])
    d1, d2 = np.array([-0.081, 0.052, 0.0011, -0.0007, 0.0]), np.array([-0.074, 0.047, 1e-05, 0.0009, 0.0])
    rotation = cv2.Rodrigues(np.array([0.004, -0.017, 0.006]))[0]
    translation = np.array([-0.1198, 0.0021, -0.0013])
    return k1, d1, k2, d2, rotation, translation


def write_storage(path: Path, entries: dict) -> Path:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        storage.write(key, value)
    storage.release()
    return path


def flow(values) -> str:
    return "[" + ", ".join(repr(float(value)) for value in np.ravel(values)) + "]"


def ros_camera_info(name: str, matrix, distortion, rectification, projection) -> str:
    """A camera_info YAML as ROS's camera_calibration_parsers (yaml-cpp) writes it."""
    return (
        f"image_width: {SIZE[0]}\nimage_height: {SIZE[1]}\ncamera_name: {name}\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {flow(matrix)}\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {flow(distortion)}\n"
        f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {flow(rectification)}\n"
        f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {flow(projection)}\n"
    )


def kalibr_camchain(k1, d1, k2, d2, rotation, translation) -> str:
    """A camchain.yaml as Kalibr (PyYAML, default style) writes it: cam1's T_cn_cnm1 takes cam0's points to cam1's."""
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rotation, translation
    camera = (
        "  cam_overlaps: [{overlap}]\n  camera_model: pinhole\n  distortion_coeffs: {distortion}\n"
        "  distortion_model: radtan\n  intrinsics: {intrinsics}\n  resolution: [{width}, {height}]\n"
        "  rostopic: /{name}/image_raw\n"
    )
    text = ""
    for name, overlap, matrix, distortion in (("cam0", 1, k1, d1), ("cam1", 0, k2, d2)):
        text += f"{name}:\n"
        if name == "cam1":
            text += "  T_cn_cnm1:\n" + "".join(f"  - {flow(row)}\n" for row in transform)
        text += camera.format(
            overlap=overlap, distortion=flow(distortion[:4]), width=SIZE[0], height=SIZE[1], name=name,
            intrinsics=flow([matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2]]),
        )  # fmt: skip
    return text


def rectified_values(calibration) -> list[float]:
    camera = StereoRectifier(calibration).rectified_calibration(SIZE)
    return [camera.focal_length, camera.cx, camera.cy, camera.baseline, camera.doffs]


def test_ros_kalibr_stereo_calib_and_camera_matrix_files_parse_to_the_opencv_yaml_rig(raw_rig, tmp_path):
    k1, d1, k2, d2, rotation, translation = raw_rig
    reference = write_storage(
        tmp_path / "stereo.yaml",
        {"K1": k1, "D1": d1, "K2": k2, "D2": d2, "R": rotation, "T": translation, "image_size": np.array(SIZE),
         "baseline_unit": "m"},
    )  # fmt: skip
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        k1, d1, k2, d2, SIZE, rotation, translation.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    # OpenCV's stereo_calib sample: two files, T in the unit of its squareSize (mm here).
    intrinsics = write_storage(tmp_path / "intrinsics.yml", {"M1": k1, "D1": d1[None], "M2": k2, "D2": d2[None]})
    extrinsics = write_storage(
        tmp_path / "extrinsics.yml",
        {"R": rotation, "T": translation[:, None] * 1000, "R1": r1, "R2": r2, "P1": p1, "P2": p2, "Q": q},
    )
    camera_matrix_naming = write_storage(
        tmp_path / "calibration.xml",
        {"cameraMatrix1": k1, "distCoeffs1": d1, "cameraMatrix2": k2, "distCoeffs2": d2, "R": rotation,
         "T": translation, "imageSize": np.array(SIZE)},
    )  # fmt: skip
    (tmp_path / "left.yaml").write_text(ros_camera_info("stereo/left", k1, d1, r1, p1))
    (tmp_path / "right.yaml").write_text(ros_camera_info("stereo/right", k2, d2, r2, p2))
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain(*raw_rig))

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # none of them is implausible
        expected = rectified_values(read_calibration(reference))
        readings = {
            "stereo_calib": read_calibration(intrinsics, "mm", second_path=extrinsics),
            "stereo_calib, files swapped": read_calibration(extrinsics, "mm", second_path=intrinsics),
            "cameraMatrix1": read_calibration(camera_matrix_naming, "m"),
            "ROS camera_info": read_calibration(tmp_path / "left.yaml", second_path=tmp_path / "right.yaml"),
            "Kalibr": read_calibration(tmp_path / "camchain.yaml"),
        }
        for name, calibration in readings.items():
            np.testing.assert_allclose(rectified_values(calibration), expected, rtol=1e-7, atol=1e-7, err_msg=name)
    assert not readings["stereo_calib"].is_rectified
    np.testing.assert_allclose(readings["ROS camera_info"].rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(readings["ROS camera_info"].translation, translation, atol=1e-12)
    for name in ("cameraMatrix1", "ROS camera_info", "Kalibr"):
        assert readings[name].image_size == SIZE, name
    assert readings["stereo_calib"].image_size is None  # stereo_calib saves no size


def kitti_projection(focal: float, cx: float, cy: float, camera_x: float) -> str:
    return " ".join(f"{value:.12e}" for value in (focal, 0, cx, -focal * camera_x, 0, focal, cy, 0, 0, 0, 1, 0))


def test_kitti_grey_or_colour_pair_parses_to_the_opencv_yaml_rig(tmp_path):
    focal, cx, cy, size = 721.5377, 609.5593, 172.854, (1242, 375)
    cameras = {0: 0.0, 1: 0.537150653, 2: -0.05984, 3: 0.4731}  # camera x in metres, as KITTI's rectified rig has it
    raw = "calib_time: 09-Jan-2012 13:57:47\n" + "".join(
        f"S_rect_0{index}: {size[0]:.6e} {size[1]:.6e}\nR_rect_0{index}: 1 0 0 0 1 0 0 0 1\n"
        f"P_rect_0{index}: {kitti_projection(focal, cx, cy, x)}\n"
        for index, x in cameras.items()
    )
    (tmp_path / "calib_cam_to_cam.txt").write_text(raw)
    (tmp_path / "000000.txt").write_text(
        "".join(f"P{index}: {kitti_projection(focal, cx, cy, x)}\n" for index, x in cameras.items())
        + "R0_rect: 1 0 0 0 1 0 0 0 1\n"
    )
    matrix = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1]])
    for pair, (left, right) in {"grey": (0, 1), "colour": (2, 3)}.items():
        baseline = cameras[right] - cameras[left]
        reference = write_storage(
            tmp_path / f"{pair}.yaml",
            {"K1": matrix, "D1": np.zeros(5), "K2": matrix, "D2": np.zeros(5), "R": np.eye(3),
             "T": np.array([-baseline, 0, 0]), "baseline_unit": "m"},
        )  # fmt: skip
        expected = StereoRectifier(read_calibration(reference)).rectified_calibration(size)
        for name in ("calib_cam_to_cam.txt", "000000.txt"):
            calibration = read_calibration(tmp_path / name, kitti_cameras=pair)
            camera = StereoRectifier(calibration).rectified_calibration(size)
            np.testing.assert_allclose(
                [camera.focal_length, camera.baseline, camera.doffs],
                [expected.focal_length, expected.baseline, expected.doffs], rtol=1e-9, err_msg=f"{name} {pair}",
            )  # fmt: skip
            assert camera.baseline == pytest.approx(baseline, rel=1e-9)
    default = StereoRectifier(read_calibration(tmp_path / "000000.txt")).rectified_calibration(size)
    assert default.baseline == pytest.approx(cameras[3] - cameras[2])  # the colour pair, as before
    with pytest.raises(CalibrationError, match=r"kitti_cameras must be one of colour, grey, got 'red'"):
        read_calibration(tmp_path / "000000.txt", kitti_cameras="red")
    with pytest.raises(CalibrationError, match=r"grey.yaml: a camera pair \(kitti_cameras, --kitti-cameras\) is"):
        read_calibration(tmp_path / "grey.yaml", kitti_cameras="grey")


def test_a_pyyaml_written_opencv_file_is_read_like_opencvs(raw_rig, tmp_path):
    k1, d1, k2, d2, rotation, translation = raw_rig
    entries = {"K1": k1, "D1": d1, "K2": k2, "D2": d2, "R": rotation, "T": translation}
    reference = write_storage(tmp_path / "opencv.yaml", entries | {"baseline_unit": "m"})
    (tmp_path / "pyyaml.yaml").write_text(
        yaml.safe_dump({key: value.tolist() for key, value in entries.items()} | {"baseline_unit": "m"})
    )
    expected = read_calibration(reference)
    calibration = read_calibration(tmp_path / "pyyaml.yaml")
    for field in ("left_matrix", "left_distortion", "right_matrix", "right_distortion", "rotation", "translation"):
        np.testing.assert_array_equal(getattr(calibration, field), getattr(expected, field), err_msg=field)


def unparseable_files(folder: Path) -> dict[str, tuple[Path, str]]:
    """Files OpenCV 5's FileStorage raises SystemError on (or, for a JSON list, cv2.error), with the message each gets."""
    written = write_storage(folder / "stereo.xml", {"K1": np.eye(3), "T": np.array([-0.1, 0, 0])}).read_text()
    body = yaml.safe_dump({"K1": np.eye(3).tolist(), "T": [-0.1, 0.0, 0.0]})
    files = {
        "empty": ("empty.yaml", "", r"the file is empty"),
        "truncated XML": (
            "truncated.xml",
            written[: len(written) // 2],
            r"not a readable OpenCV FileStorage file "
            r"\(line \d+: [^()]+\)",
        ),  # fmt: skip
        "JSON list": ("list.json", "[1, 2, 3]", r"not a mapping of named entries at the top \(it holds a list\)"),
        "PyYAML-written under OpenCV's header": (
            "headed.yaml",
            "%YAML:1.0\n" + body,
            r"not a readable OpenCV FileStorage file \(line 3: Incorrect indentation\)",
        ),
        "broken YAML": (
            "broken.yaml",
            body.replace("- - 1.0", "- - [1.0", 1),
            r"not a readable YAML file \(line \d+: ",
        ),
    }
    for name, text, _ in files.values():
        (folder / name).write_text(text)
    return {kind: (folder / name, message) for kind, (name, _, message) in files.items()}


@pytest.mark.parametrize(
    "kind", ["empty", "truncated XML", "JSON list", "PyYAML-written under OpenCV's header", "broken YAML"]
)
def test_files_opencv_cannot_parse_are_one_line_errors_naming_the_file(tmp_path, kind):
    path, message = unparseable_files(tmp_path)[kind]
    with pytest.raises(CalibrationError, match=f"^{re.escape(str(path))}: {message}") as error:
        read_calibration(path, baseline_unit="m")
    assert "\n" not in str(error.value) and "OpenCV(" not in str(error.value)


@pytest.mark.parametrize(
    ("name", "text", "second", "message"),
    [
        ("left.yaml", "camera_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\nprojection_matrix: "
         "{rows: 3, cols: 4, data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}\n", None,
         r"left.yaml: a ROS camera_info describes one camera; give the right camera's file as well"),
        ("camera.yaml", "image_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n"
         "  dt: d\n  data: [500., 0., 320., 0., 500., 240., 0., 0., 1.]\ndistortion_coefficients: [0, 0, 0, 0, 0]\n",
         None, r"camera.yaml: a single camera's calibration \(camera_matrix without a second camera"),
        ("camchain.yaml", "cam0:\n  camera_model: pinhole\n  distortion_model: equidistant\n  intrinsics: [1, 1, 0, 0]\n",
         None, r"camchain.yaml: cam0: distortion_model 'equidistant' is not supported \(only radtan, none; "),
        ("camchain.yaml", "cam0:\n  camera_model: omni\n  intrinsics: [1, 1, 1, 0, 0]\n", None,
         r"camchain.yaml: cam0: camera_model 'omni' is not supported \(only pinhole\)"),
        ("SN1234.conf", "[LEFT_CAM_HD]\nfx=700\n", None, r"SN1234.conf: a Stereolabs ZED .conf calibration is not "),
        ("calib.txt", "cam0=[1 0 0; 0 1 0; 0 0 1]\n", "extrinsics.yml", r"calib.txt: a KITTI or Middlebury "
         r"calibration is complete in one file; a second file \(.*extrinsics.yml\) goes only with"),
        ("other.yaml", "focal: 3\n", None, r"other.yaml: not a known calibration format \(OpenCV .*ROS camera_info"),
    ],
)  # fmt: skip
def test_formats_not_supported_are_named_in_their_refusal(tmp_path, name, text, second, message):
    (tmp_path / name).write_text(text)
    if second is not None:
        (tmp_path / second).write_text("%YAML:1.0\nR: [1, 0, 0]\n")
    with pytest.raises(CalibrationError, match=message) as error:
        read_calibration(tmp_path / name, second_path=None if second is None else tmp_path / second)
    assert "\n" not in str(error.value)


def test_every_image_size_a_calibration_states_is_enforced(raw_rig, tmp_path):
    k1, d1, k2, d2, rotation, translation = raw_rig
    r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(
        k1, d1, k2, d2, SIZE, rotation, translation.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    (tmp_path / "left.yaml").write_text(ros_camera_info("stereo/left", k1, d1, r1, p1))
    (tmp_path / "right.yaml").write_text(ros_camera_info("stereo/right", k2, d2, r2, p2))
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain(*raw_rig))
    paths = write_formats(tmp_path, 500.0, 319.5, 239.5, 0.1, size=SIZE)
    readings = {
        "ROS": read_calibration(tmp_path / "left.yaml", second_path=tmp_path / "right.yaml"),
        "Kalibr": read_calibration(tmp_path / "camchain.yaml"),
        **{path.name: read_calibration(path) for path in paths if path.name != "000000.txt"},  # KITTI's has none
    }
    for name, calibration in readings.items():
        with pytest.raises(CalibrationError, match=r" is for 640x480 images but a 320x240 image is 320x240$"):
            StereoRectifier(calibration).rectified_calibration((320, 240))
        assert calibration.image_size == SIZE, name
    (tmp_path / "right.yaml").write_text(
        ros_camera_info("r", k2, d2, r2, p2).replace("image_width: 640", "image_width: 320")
    )
    with pytest.raises(CalibrationError, match=r"left.yaml is for 640x480 images but .*right.yaml for 320x480$"):
        read_calibration(tmp_path / "left.yaml", second_path=tmp_path / "right.yaml")
