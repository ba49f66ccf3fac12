"""
The YAML calibrations of ROS and Kalibr, as their tools write them (read through
[`~vitas_hf.camera.documents.read_document`]). Both describe unrectified cameras; their pairs are rectified here
from the rig's R and T, as any other rig's. Translations are in metres, by both formats' definition.

- ROS `camera_info` (`camera_calibration`'s output, one file per camera, the left and the right one):
  `image_width`, `image_height` (enforced), `camera_matrix`, `distortion_model` (`plumb_bob` or
  `rational_polynomial`), `distortion_coefficients`, `rectification_matrix` and `projection_matrix`, each matrix a
  mapping of `rows`, `cols`, `data`. The rig's R and T are those of the two cameras' rectifications: with `R1`, `R2`
  the rectification matrices and `P1`, `P2` the projections (`P[0, 3] = f * (camera x)` in the rectified frame),
  `R = R2^T R1` and `T = R2^T [(P2[0, 3] / P2[0, 0] - P1[0, 3] / P1[0, 0]), 0, 0]`.
- Kalibr `camchain.yaml`: `cam0` (left) and `cam1` (right), each with `camera_model` (`pinhole`), `intrinsics`
  `[fu, fv, pu, pv]`, `distortion_model` (`radtan`: `[k1, k2, p1, p2]`, OpenCV's; or `none`),
  `distortion_coeffs` and `resolution` `[width, height]` (enforced); `cam1`'s `T_cn_cnm1` (4x4) takes points from
  cam0's frame to cam1's: R and T are its rotation and translation. Cameras after `cam1` are not used.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .calibration import CalibrationError, StereoCalibration, check_defined_unit
from .entries import array_entry

ROS_DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
"""ROS `distortion_model`s that are OpenCV's (k1, k2, p1, p2, k3[, k4, k5, k6]), with their number of coefficients."""
KALIBR_DISTORTION_MODELS = {"radtan": 4, "none": 0}
"""Kalibr `distortion_model`s that are OpenCV's, with their number of coefficients."""


def is_ros_camera_info(tree: Mapping[str, Any]) -> bool:
    """Whether a file's entries are a ROS `camera_info` (a `camera_matrix` and a `projection_matrix`)."""
    return "camera_matrix" in tree and "projection_matrix" in tree


def is_kalibr_camchain(tree: Mapping[str, Any]) -> bool:
    """Whether a file's entries are a Kalibr camera chain (`cam0` with `intrinsics`)."""
    return isinstance(tree.get("cam0"), Mapping) and "intrinsics" in tree["cam0"]


def _ros_camera(tree: Mapping[str, Any], source: str) -> dict[str, Any]:
    model = tree.get("distortion_model", "plumb_bob")
    if model not in ROS_DISTORTION_MODELS:
        raise CalibrationError(
            f"{source}: distortion_model {model!r} is not supported (only {', '.join(ROS_DISTORTION_MODELS)}, "
            "OpenCV's pinhole models; equidistant is a fisheye model)"
        )
    distortion = array_entry(tree, "distortion_coefficients", source)
    if distortion.size > ROS_DISTORTION_MODELS[model]:
        raise CalibrationError(
            f"{source}: distortion_coefficients has {distortion.size} values, {model} has "
            f"{ROS_DISTORTION_MODELS[model]}"
        )
    return {
        "matrix": array_entry(tree, "camera_matrix", source, 9).reshape(3, 3),
        "distortion": distortion,
        "rectification": array_entry(tree, "rectification_matrix", source, 9).reshape(3, 3),
        "projection": array_entry(tree, "projection_matrix", source, 12).reshape(3, 4),
        "size": tuple(int(array_entry(tree, key, source, 1)[0]) for key in ("image_width", "image_height")),
    }


def rig_from_ros_camera_infos(
    left_tree: Mapping[str, Any],
    right_tree: Mapping[str, Any],
    sources: tuple[str, str],
    baseline_unit: str | None = None,
) -> StereoCalibration:
    """The rig of a left and a right ROS `camera_info`; `baseline_unit` may only be `"m"`, ROS's."""
    source = f"{sources[0]} + {sources[1]}"
    check_defined_unit(baseline_unit, "m", "a ROS camera_info's projection_matrix translation", source)
    left, right = _ros_camera(left_tree, sources[0]), _ros_camera(right_tree, sources[1])
    if left["size"] != right["size"]:
        raise CalibrationError(
            f"{sources[0]} is for {left['size'][0]}x{left['size'][1]} images but {sources[1]} for "
            f"{right['size'][0]}x{right['size'][1]}"
        )
    for camera, name in ((left, sources[0]), (right, sources[1])):
        projection = camera["projection"]
        if not projection[0, 0] > 0:
            raise CalibrationError(f"{name}: projection_matrix has a focal length that is not positive")
        if abs(projection[1, 3]) > 1e-9 * max(abs(projection[0, 3]), 1.0):
            raise CalibrationError(
                f"{name}: projection_matrix moves the camera vertically (P[1, 3] = {projection[1, 3]:.6g}); only "
                "side-by-side rigs are supported"
            )
    rectified_offset = (
        right["projection"][0, 3] / right["projection"][0, 0] - left["projection"][0, 3] / left["projection"][0, 0]
    )
    if rectified_offset == 0:
        raise CalibrationError(
            f"{source}: projection_matrix P[0, 3] is the same in both files: no baseline (are these the left and "
            "the right camera_info of one stereo calibration?)"
        )
    rotation = right["rectification"].T @ left["rectification"]
    translation = right["rectification"].T @ np.array([rectified_offset, 0.0, 0.0])
    return StereoCalibration(
        left["matrix"], left["distortion"], right["matrix"], right["distortion"], rotation, translation,
        left["size"], source,
    )  # fmt: skip


def _kalibr_camera(tree: Mapping[str, Any], name: str, source: str) -> dict[str, Any]:
    camera = tree.get(name)
    if not isinstance(camera, Mapping):
        raise CalibrationError(f"{source}: no {name} entry (a stereo camera chain has cam0 and cam1)")
    where = f"{source}: {name}"
    model = camera.get("camera_model", "pinhole")
    if model != "pinhole":
        raise CalibrationError(f"{where}: camera_model {model!r} is not supported (only pinhole)")
    distortion_model = camera.get("distortion_model", "none")
    if distortion_model not in KALIBR_DISTORTION_MODELS:
        raise CalibrationError(
            f"{where}: distortion_model {distortion_model!r} is not supported (only "
            f"{', '.join(KALIBR_DISTORTION_MODELS)}; equidistant and fov are fisheye models)"
        )
    count = KALIBR_DISTORTION_MODELS[distortion_model]
    distortion = array_entry(camera, "distortion_coeffs", where, count) if count else np.zeros(4)
    fu, fv, pu, pv = array_entry(camera, "intrinsics", where, 4)
    return {
        "matrix": np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]]),
        "distortion": distortion,
        "size": tuple(int(value) for value in array_entry(camera, "resolution", where, 2)),
    }


def rig_from_kalibr_camchain(
    tree: Mapping[str, Any], source: str, baseline_unit: str | None = None
) -> StereoCalibration:
    """The rig of a Kalibr `camchain.yaml`'s `cam0` and `cam1`; `baseline_unit` may only be `"m"`, Kalibr's."""
    check_defined_unit(baseline_unit, "m", "a Kalibr camera chain's T_cn_cnm1", source)
    left, right = _kalibr_camera(tree, "cam0", source), _kalibr_camera(tree, "cam1", source)
    if left["size"] != right["size"]:
        raise CalibrationError(
            f"{source}: cam0's resolution is {left['size'][0]}x{left['size'][1]} but cam1's "
            f"{right['size'][0]}x{right['size'][1]}; both views must have one size"
        )
    transform = array_entry(tree["cam1"], "T_cn_cnm1", f"{source}: cam1", 16).reshape(4, 4)
    return StereoCalibration(
        left["matrix"], left["distortion"], right["matrix"], right["distortion"], transform[:3, :3],
        transform[:3, 3], left["size"], source,
    )  # fmt: skip


__all__ = [
    "KALIBR_DISTORTION_MODELS",
    "ROS_DISTORTION_MODELS",
    "is_kalibr_camchain",
    "is_ros_camera_info",
    "rig_from_kalibr_camchain",
    "rig_from_ros_camera_infos",
]
