"""
Disparity geometry, in one place: which disparity values count ([`valid_disparity_mask`]), depth from disparity
and back ([`disparity_to_depth`], [`depth_to_disparity`]) and the rule for the camera a user gives
([`check_depth_camera`]), and the ground truth's fine structure that the loss can weight ([`depth_edge_mask`],
[`thin_structure_mask`]). Losses, metrics, visualisation, the data transforms, the pipeline and `vitas-hf predict`
all call these; each works on torch tensors and numpy arrays alike and returns the same kind it was given.
"""

from __future__ import annotations

import functools
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F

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


def _as_tensor_function(function):
    """Runs a function of (..., H, W) tensors on numpy arrays too, returning the kind it was given."""

    @functools.wraps(function)
    def wrapped(disparity: DisparityMap, *args, **kwargs) -> DisparityMap:
        if isinstance(disparity, torch.Tensor):
            return function(disparity, *args, **kwargs)
        return function(torch.from_numpy(np.asarray(disparity, np.float32)), *args, **kwargs).numpy()

    return wrapped


def _pad_along(mask: torch.Tensor, dim: int, before: int, after: int) -> torch.Tensor:
    """`mask` with `before` and `after` False (0) entries added along `dim` (-1: columns, -2: rows)."""
    return F.pad(mask, (before, after) if dim == -1 else (0, 0, before, after))


def _steps(disparity: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """(..., H, W - 1) or (..., H - 1, W): each pixel's disparity minus its predecessor's along `dim`, 0 where
    either is unknown."""
    both = valid.narrow(dim, 1, valid.shape[dim] - 1) & valid.narrow(dim, 0, valid.shape[dim] - 1)
    step = torch.where(valid, disparity, torch.zeros_like(disparity)).diff(dim=dim)
    return torch.where(both, step, torch.zeros_like(step))


def _dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """(..., H, W) bool: `mask` grown by a (2 radius + 1)-px square."""
    if radius == 0:
        return mask
    shape = mask.shape
    grown = F.max_pool2d(mask.reshape(-1, 1, *shape[-2:]).float(), 2 * radius + 1, stride=1, padding=radius)
    return grown.reshape(shape) > 0


@_as_tensor_function
def depth_edge_mask(disparity: DisparityMap, jump: float = 1.0, radius: int = 2) -> DisparityMap:
    """
    The pixels near a depth edge: within `radius` px (a square) of a pair of 4-neighbours, both valid
    ([`valid_disparity_mask`]), whose disparities differ by more than `jump` px.

    Args:
        disparity: (..., H, W) ground-truth disparity (0, NaN or inf where unknown), a tensor or an array.
        jump: the smallest disparity difference between neighbours that makes an edge.
        radius: how far from the edge a pixel may lie.

    Returns:
        A boolean (..., H, W) tensor or array; unknown pixels near an edge are in it too.
    """
    valid = valid_disparity_mask(disparity)
    edges = torch.zeros_like(valid)
    for dim in (-1, -2):
        jumps = _steps(disparity, valid, dim).abs() > jump  # both pixels of the pair are at the edge
        edges |= _pad_along(jumps, dim, 1, 0) | _pad_along(jumps, dim, 0, 1)
    return _dilate(edges, radius)


def _any_in_window(mask: torch.Tensor, before: int, after: int, dim: int) -> torch.Tensor:
    """(N, 1, H, W) bool: whether `mask` holds anywhere from `before` px before each pixel to `after` px after it
    along `dim`."""
    kernel = (1, before + after + 1) if dim == -1 else (before + after + 1, 1)
    return F.max_pool2d(_pad_along(mask.float(), dim, before, after), kernel, stride=1) > 0


@_as_tensor_function
def thin_structure_mask(disparity: DisparityMap, max_width: int = 5, jump: float = 1.0) -> DisparityMap:
    """
    The pixels of thin near structures (rods, wires, spokes, fences): valid pixels that
    - stand more than `jump` px of disparity in front of the grey-level opening of the disparity by a square wider
      than `max_width` (odd), which removes every near structure narrower than the square (a white top-hat), and
    - lie between a step up and a step down of more than `jump` px, both within that width, along the rows or the
      columns (so that the uphill border of a wide slanted surface, which the opening lowers too, is not thin).
    Unknown pixels take part in neither the opening nor the steps, so sparse ground truth does not make its isolated
    pixels thin.

    Args:
        disparity: (..., H, W) ground-truth disparity (0, NaN or inf where unknown), a tensor or an array.
        max_width: the widest structure, in px, that counts as thin.
        jump: how far in front of its surroundings (in px of disparity) a structure must stand.

    Returns:
        A boolean (..., H, W) tensor or array.
    """
    shape = disparity.shape
    flat = disparity.reshape(-1, 1, *shape[-2:]).float()
    valid = valid_disparity_mask(flat)
    size = max_width + 2 if max_width % 2 else max_width + 3  # an odd square wider than `max_width`
    # The square may reach past the image, whose edge values continue there (else every border would look thin).
    padded = F.pad(torch.where(valid, flat, torch.inf), (size - 1,) * 4, mode="replicate")
    eroded = -F.max_pool2d(-padded, size, stride=1)
    opened = F.max_pool2d(torch.where(torch.isfinite(eroded), eroded, -torch.inf), size, stride=1)
    in_front = torch.isfinite(opened) & (flat - opened > jump)
    between_steps = torch.zeros_like(valid)
    for dim in (-1, -2):
        step = _steps(flat, valid, dim)
        rising = _pad_along(step > jump, dim, 1, 0)  # at the pixel after a step up
        falling = _pad_along(-step > jump, dim, 0, 1)  # at the pixel before a step down
        between_steps |= _any_in_window(rising, size - 1, 0, dim) & _any_in_window(falling, 0, size - 1, dim)
    return (valid & in_front & between_steps).reshape(shape)


__all__ = [
    "check_depth_camera",
    "depth_edge_mask",
    "depth_to_disparity",
    "disparity_to_depth",
    "thin_structure_mask",
    "valid_disparity_mask",
]
