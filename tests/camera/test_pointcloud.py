"""Points from disparity (a fronto-parallel plane, a slanted one) and the PLY writer against its reader and the spec."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vitas_hf.camera import RectifiedCalibration
from vitas_hf.pointcloud import PlyFileError, disparity_to_points, read_ply, write_ply

CAMERA = RectifiedCalibration(focal_length=500.0, cx=61.5, cy=40.25, baseline=0.2, doffs=7.5, image_size=(120, 90))


def test_a_fronto_parallel_plane_lies_on_its_plane():
    depth = 3.0
    disparity = np.full((90, 120), CAMERA.focal_length * CAMERA.baseline / depth - CAMERA.doffs, np.float32)
    points, colours = disparity_to_points(disparity, CAMERA)
    assert colours is None and points.shape == (90 * 120, 3) and points.dtype == np.float32
    assert np.abs(points[:, 2] - depth).max() < 0.005 * depth
    # Each point is on its pixel's ray: x = (u - cx) Z / f, y = (v - cy) Z / f.
    rows, columns = np.divmod(np.arange(90 * 120), 120)
    np.testing.assert_allclose(points[:, 0], (columns - CAMERA.cx) * points[:, 2] / CAMERA.focal_length, atol=1e-5)
    np.testing.assert_allclose(points[:, 1], (rows - CAMERA.cy) * points[:, 2] / CAMERA.focal_length, atol=1e-5)


def test_a_slanted_plane_stays_planar_and_the_mask_and_max_depth_drop_points():
    # The plane Z = 2 + 0.5 X seen by the camera: disparity + doffs = f B / Z is affine in the pixel column.
    columns = np.arange(120, dtype=np.float64)
    slope = 0.5
    depth = 2.0 / (1 - slope * (columns - CAMERA.cx) / CAMERA.focal_length)
    disparity = np.tile(CAMERA.focal_length * CAMERA.baseline / depth - CAMERA.doffs, (90, 1)).astype(np.float32)
    disparity[0, 0] = np.nan
    valid = np.ones((90, 120), bool)
    valid[5:10] = False
    colours = np.random.default_rng(0).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    points, kept = disparity_to_points(torch.from_numpy(disparity), CAMERA, valid_mask=valid, colors=colours)
    assert len(points) == 85 * 120 - 1
    np.testing.assert_allclose(points[:, 2], 2.0 + slope * points[:, 0], rtol=5e-3)
    np.testing.assert_array_equal(kept[0], colours[0, 1])
    near, _ = disparity_to_points(disparity, CAMERA, max_depth=2.0)
    assert 0 < len(near) < 90 * 120 - 1 and near[:, 2].max() <= 2.0


def test_inputs_of_another_size_than_the_disparity_are_named():
    disparity = np.full((90, 120), 10.0, np.float32)
    colours = np.zeros((90, 120, 3), np.uint8)
    with pytest.raises(
        ValueError, match=r"colors must be \(H, W, 3\) uint8 of the disparity's 10x120, got \(90, 120, 3\)"
    ):
        disparity_to_points(disparity[:10], CAMERA, colors=colours)
    with pytest.raises(ValueError, match=r"valid_mask has shape \(10, 120\), the disparity \(90, 120\)"):
        CAMERA.depth(disparity, np.ones((10, 120), bool))


def test_points_through_q_equal_points_through_the_camera():
    disparity = np.random.default_rng(1).uniform(5, 40, (90, 120)).astype(np.float32)
    np.testing.assert_array_equal(
        disparity_to_points(disparity, CAMERA)[0], disparity_to_points(disparity, CAMERA.Q)[0]
    )


def test_ply_is_binary_little_endian_per_the_spec_and_reads_back(tmp_path):
    rng = np.random.default_rng(2)
    points = rng.normal(size=(257, 3)).astype(np.float32)
    colours = rng.integers(0, 256, (257, 3), dtype=np.uint8)
    write_ply(tmp_path / "cloud.ply", points, colours)
    data = (tmp_path / "cloud.ply").read_bytes()
    header, _, body = data.partition(b"end_header\n")
    assert header.decode("ascii").splitlines() == [
        "ply",
        "format binary_little_endian 1.0",
        "comment vitas-hf point cloud: metres, rectified left camera frame (x right, y down, z forward)",
        "element vertex 257",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ]
    assert len(body) == 257 * (3 * 4 + 3)  # packed, no padding
    assert np.frombuffer(body[:4], "<f4")[0] == points[0, 0]
    vertices = read_ply(tmp_path / "cloud.ply")
    np.testing.assert_array_equal(np.stack([vertices[name] for name in "xyz"], axis=1), points)
    np.testing.assert_array_equal(np.stack([vertices[name] for name in ("red", "green", "blue")], axis=1), colours)

    write_ply(tmp_path / "plain.ply", points[:0])
    assert read_ply(tmp_path / "plain.ply")["x"].shape == (0,)
    (tmp_path / "cut.ply").write_bytes(data[:-10])
    with pytest.raises(PlyFileError, match="cut.ply: truncated"):
        read_ply(tmp_path / "cut.ply")
