"""Point clouds from disparity and PLY files: moved to [`vitas_hf.camera.pointcloud`]; this module re-exports it."""

from .camera.pointcloud import PlyFileError, disparity_to_points, read_ply, write_ply

__all__ = ["PlyFileError", "disparity_to_points", "read_ply", "write_ply"]
