"""
Disparity geometry, in one place: which disparity values count ([`valid_disparity_mask`]), depth from disparity
and back ([`disparity_to_depth`], [`depth_to_disparity`]) and the rule for the camera a user gives
([`check_depth_camera`]). Losses, metrics, visualisation, the data transforms, the pipeline and `vitas-hf predict`
all call these; each works on torch tensors and numpy arrays alike and returns the same kind it was given.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

DisparityMap = TypeVar("DisparityMap", torch.Tensor, np.ndarray)


def valid_disparity_mask(disparity: DisparityMap, max_disparity: float | None = None) -> DisparityMap:
    """
    The pixels whose disparity counts: finite and `0 < disparity < max_disparity` (0 marks unknown ground truth;
    `max_disparity=None` drops the upper bound).

    Args:
        disparity: a disparity map in pixels, any shape, a torch tensor or a numpy array.
        max_disparity: values at or above it do not count (the released code's `max_disp`, 192).

    Returns:
        A boolean tensor or array of the shape of `disparity`.
    """
    if isinstance(disparity, torch.Tensor):
        valid = torch.isfinite(disparity) & (disparity > 0)
    else:
        disparity = np.asarray(disparity)
        valid = np.isfinite(disparity) & (disparity > 0)
    if max_disparity is not None:
        valid &= disparity < max_disparity
    return valid


def _where(condition: DisparityMap, values: DisparityMap, other: float) -> DisparityMap:
    if isinstance(condition, torch.Tensor):
        return torch.where(condition, values, torch.full_like(values, other))
    return np.where(condition, values, other).astype(values.dtype, copy=False)


def disparity_to_depth(
    disparity: DisparityMap, focal_length: float, baseline: float, doffs: float = 0.0
) -> DisparityMap:
    """
    Depth from disparity: `focal_length * baseline / (disparity + doffs)`, in the unit of `baseline`.

    Args:
        disparity: a disparity map in pixels, any shape (tensor or array).
        focal_length: the focal length of the rectified cameras in pixels, at the resolution of `disparity`.
        baseline: the distance between the two camera centres (metres for depth in metres).
        doffs: the difference of the two cameras' principal points in pixels (`cx_right - cx_left`, Middlebury's
            `doffs`); 0 for KITTI-style rectification.

    Returns:
        Depth like `disparity`; 0 where the disparity is not valid ([`valid_disparity_mask`]) or `disparity + doffs`
        is not positive (no finite depth), never inf or NaN.
    """
    valid = valid_disparity_mask(disparity) & (disparity + doffs > 0)
    return _where(valid, focal_length * baseline / (_where(valid, disparity, 1.0 - doffs) + doffs), 0.0)


def depth_to_disparity(depth: DisparityMap, focal_length: float, baseline: float, doffs: float = 0.0) -> DisparityMap:
    """
    Disparity in pixels from depth (in the unit of `baseline`): `focal_length * baseline / depth - doffs`, the inverse
    of [`disparity_to_depth`]; 0 (unknown) where the depth is not finite and positive.
    """
    valid = valid_disparity_mask(depth)
    return _where(valid, focal_length * baseline / _where(valid, depth, 1.0) - doffs, 0.0)


def check_depth_camera(
    focal_length: float | None, baseline: float | None, names: tuple[str, str] = ("focal_length", "baseline")
) -> None:
    """
    The rule for the camera of [`disparity_to_depth`] where a user gives it (the pipeline, `vitas-hf predict`): both
    or neither, and both positive. `names` are the two options as the user spells them, for the message.

    Raises:
        ValueError: one line naming the two options.
    """
    if (focal_length is None) != (baseline is None):
        raise ValueError(
            f"Depth needs both {names[0]} and {names[1]} (focal length in pixels, baseline in metres); got only one"
        )
    if focal_length is not None and not (focal_length > 0 and baseline > 0):
        raise ValueError(f"{names[0]} and {names[1]} must be positive, got {focal_length} and {baseline}")


__all__ = ["check_depth_camera", "depth_to_disparity", "disparity_to_depth", "valid_disparity_mask"]
