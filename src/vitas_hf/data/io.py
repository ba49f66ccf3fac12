"""Reading and writing stereo images and disparity maps (PNG/JPEG images, PFM, 16-bit PNG, `.npy`, OpenEXR).

Every reader returns arrays with the top row first and raises an error that names the file and the problem:
[`ImageFileError`] for images, [`DisparityFileError`] for disparity maps.
"""

from __future__ import annotations

import glob
import io
import logging
import os
import re
import warnings
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ..disparity import valid_disparity_mask
from ..errors import DisparityFileError, ImageFileError, ImageWarning

logger = logging.getLogger(__name__)

KITTI_DISPARITY_SCALE = 256.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
"""The suffixes (lower case) of the image files looked for in folders (stereo pairs, datasets, textures)."""
KITTI_MAX_DISPARITY = 65535 / KITTI_DISPARITY_SCALE
"""The largest disparity a KITTI 16-bit PNG holds (255.996 px); larger values are clipped to it."""
_PFM_DIMENSIONS = re.compile(rb"^\s*(\d+)\s+(\d+)\s*$")


def _read_bytes(path: str | os.PathLike, error: type[ValueError]) -> bytes:
    try:
        with open(path, "rb") as file:
            return file.read()
    except OSError as exc:
        raise error(f"{os.fspath(path)}: cannot be read ({exc.strerror or exc})") from exc


def _decode(path: str | os.PathLike, error: type[ValueError]) -> np.ndarray:
    """Decodes an image file with OpenCV, keeping its bit depth and channels (`cv2.IMREAD_UNCHANGED`)."""
    data = np.frombuffer(_read_bytes(path, error), dtype=np.uint8)
    decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if decoded is None:
        raise error(f"{os.fspath(path)}: not a decodable image (empty, truncated or corrupt)")
    return decoded


_UPRIGHT: dict[int, Callable[[np.ndarray], np.ndarray]] = {
    2: lambda image: image[:, ::-1],
    3: lambda image: image[::-1, ::-1],
    4: lambda image: image[::-1],
    5: lambda image: image.swapaxes(0, 1),
    6: lambda image: np.rot90(image, -1),
    7: lambda image: image.swapaxes(0, 1)[::-1, ::-1],
    8: lambda image: np.rot90(image, 1),
}
"""What turns an image stored with each EXIF orientation (2 to 8; 1 is upright) upright, as PIL's `exif_transpose`."""


def _orientation(image: Image.Image) -> int:
    """
    The EXIF orientation (1 to 8; 1 upright) that decoding leaves to apply to an image opened with PIL, from its
    header only: a PNG's eXIf chunk is read when it precedes the pixels (to not decode the file twice); a TIFF's is
    applied by OpenCV's and PIL's decoders themselves (PIL reports the turned size).
    """
    if image.format == "TIFF" or (image.format == "PNG" and "exif" not in image.info):
        return 1
    orientation = image.getexif().get(0x0112, 1)
    return orientation if orientation in _UPRIGHT else 1


def read_image(path: str | os.PathLike, keep_depth: bool = False) -> np.ndarray:
    """
    Reads an image as RGB, turned upright by its EXIF orientation (JPEG, WebP, a PNG's eXIf chunk; OpenCV's decoder
    turns TIFFs), as viewers show it. Each view of a pair is turned by its own tag: views turned differently fail the pair's size check.

    By default grayscale images are repeated to 3 channels, an alpha channel is dropped and 16-bit images are scaled
    to 8 bits (`round(value / 257)`, so 65535 maps to 255): what the model takes. With `keep_depth` the file's bit
    depth and a grayscale image's single channel are kept (to write rectified views as they came, [`write_image`]),
    and a dropped alpha channel warns ([`ImageWarning`]); a gray PNG with alpha comes back RGB (OpenCV decodes it so).

    Returns:
        `np.ndarray` of shape (H, W, 3), dtype uint8, RGB; with `keep_depth`, (H, W) gray or (H, W, 3) RGB, uint8 or
        uint16.

    Raises:
        ImageFileError: the file is missing, unreadable or not a supported image.
    """
    image = _decode(path, ImageFileError)
    if image.dtype not in (np.uint8, np.uint16):
        raise ImageFileError(f"{os.fspath(path)}: unsupported pixel type {image.dtype} (expected 8 or 16 bits)")
    if image.ndim == 3 and image.shape[2] not in (1, 3, 4):
        raise ImageFileError(f"{os.fspath(path)}: unsupported number of channels {image.shape[2]}")
    try:
        with Image.open(path) as header:
            orientation = _orientation(header)
    except OSError:  # a format OpenCV decodes and PIL does not know (UnidentifiedImageError): no EXIF read
        orientation = 1
    if orientation != 1:
        image = np.ascontiguousarray(_UPRIGHT[orientation](image))
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3:
        if image.shape[2] == 4 and keep_depth:
            warnings.warn(f"{os.fspath(path)}: its alpha channel is dropped", ImageWarning, stacklevel=2)
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if keep_depth:
        return image
    if image.dtype == np.uint16:
        image = np.round(image / 257.0).astype(np.uint8)
    return np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """
    Reads a PFM file (Portable Float Map, as in SceneFlow and Middlebury).

    PFM stores rows bottom-up; the returned array has the top row first. A negative scale in the header means
    little-endian data, a positive one big-endian.

    Returns:
        `np.ndarray` float32 of shape (H, W) for a `Pf` (one channel) file or (H, W, 3) for a `PF` file.

    Raises:
        DisparityFileError: the file is missing, unreadable or malformed.
    """
    name = os.fspath(path)
    lines = _read_bytes(path, DisparityFileError).split(b"\n", 3)
    if len(lines) < 4:
        raise DisparityFileError(f"{name}: truncated PFM header (expected identifier, size and scale lines)")
    identifier, dimensions, scale_line, data = lines[0].strip(), lines[1], lines[2], lines[3]
    channels = {b"PF": 3, b"Pf": 1}.get(identifier)
    if channels is None:
        raise DisparityFileError(f"{name}: not a PFM file (identifier {identifier[:16]!r}, expected b'PF' or b'Pf')")
    match = _PFM_DIMENSIONS.match(dimensions)
    if match is None:
        raise DisparityFileError(f"{name}: malformed PFM size line {dimensions[:32]!r} (expected 'width height')")
    width, height = int(match.group(1)), int(match.group(2))
    try:
        scale = float(scale_line)
    except ValueError:
        raise DisparityFileError(f"{name}: malformed PFM scale line {scale_line[:32]!r}") from None
    if scale == 0:
        raise DisparityFileError(f"{name}: PFM scale is 0 (its sign gives the byte order)")
    expected = width * height * channels * 4
    if len(data) < expected:
        raise DisparityFileError(f"{name}: truncated PFM data ({len(data)} bytes, expected {expected})")
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    array = np.frombuffer(data, dtype=dtype, count=width * height * channels)
    shape = (height, width) if channels == 1 else (height, width, 3)
    return np.ascontiguousarray(array.reshape(shape)[::-1], dtype=np.float32)


def write_pfm(path: str | os.PathLike, array: np.ndarray) -> None:
    """
    Writes a float array of shape (H, W) or (H, W, 3) as PFM (little-endian, rows bottom-up as the format wants).

    [`read_pfm`] gives back exactly the same float32 values.
    """
    array = np.asarray(array)
    if array.ndim == 2:
        identifier = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        identifier = b"PF"
    else:
        raise ValueError(f"write_pfm expects an array of shape (H, W) or (H, W, 3), got {array.shape}")
    height, width = array.shape[:2]
    header = identifier + f"\n{width} {height}\n-1.0\n".encode()
    with open(path, "wb") as file:
        file.write(header + np.ascontiguousarray(array[::-1], dtype="<f4").tobytes())


def read_kitti_disparity(
    path: str | os.PathLike, scale: float = KITTI_DISPARITY_SCALE
) -> tuple[np.ndarray, np.ndarray]:
    """
    Reads a KITTI disparity map: a 16-bit one-channel PNG holding `disparity * scale` (KITTI: 256), 0 where unknown.

    Returns:
        `(disparity, valid)`: float32 (H, W) disparity in pixels and a bool (H, W) mask of known pixels (value > 0).

    Raises:
        DisparityFileError: the file is missing, unreadable, not an image, or not a 16-bit one-channel PNG.
    """
    encoded = _decode(path, DisparityFileError)
    if encoded.dtype != np.uint16 or encoded.ndim != 2:
        channels = 1 if encoded.ndim == 2 else encoded.shape[2]
        raise DisparityFileError(
            f"{os.fspath(path)}: not a KITTI disparity map (expected a 16-bit one-channel PNG, got {encoded.dtype} "
            f"with {channels} channel(s))"
        )
    return (encoded / scale).astype(np.float32), encoded > 0


def read_float_disparity(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """
    Reads a float disparity map from a `.pfm`, `.npy` (a 2-D array) or `.exr` file (OpenEXR, where the installed
    OpenCV reads it: pip's builds need `OPENCV_IO_ENABLE_OPENEXR=1`, some have no OpenEXR at all). The first channel
    of a 3-channel file is the disparity.

    Returns:
        `(disparity, valid)`: float32 (H, W) and bool (H, W), valid where finite and positive (0, inf, NaN: unknown).

    Raises:
        DisparityFileError: the file is missing, unreadable, of another kind or not a 2-D map.
    """
    name, suffix = os.fspath(path), os.path.splitext(os.fspath(path))[1].lower()
    if suffix == ".pfm":
        disparity = read_pfm(path)
    elif suffix == ".npy":
        try:
            disparity = np.load(io.BytesIO(_read_bytes(path, DisparityFileError)), allow_pickle=False)
        except ValueError as exc:
            raise DisparityFileError(f"{name}: not a numpy .npy array ({exc})") from None
    elif suffix == ".exr":
        data = np.frombuffer(_read_bytes(path, DisparityFileError), dtype=np.uint8)
        disparity = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if disparity is None:
            raise DisparityFileError(
                f"{name}: OpenCV cannot decode it (OpenEXR support: set OPENCV_IO_ENABLE_OPENEXR=1, or an OpenCV built "
                "with OpenEXR; or convert it to .pfm / .npy)"
            )
    else:
        raise DisparityFileError(f"{name}: not a float disparity file (expected .pfm, .npy or .exr)")
    if disparity.ndim == 3 and disparity.shape[2] in (1, 3, 4):
        disparity = disparity[..., 0]
    if disparity.ndim != 2 or not np.issubdtype(disparity.dtype, np.number):
        raise DisparityFileError(f"{name}: expected a 2-D disparity map, got {disparity.dtype} {disparity.shape}")
    disparity = disparity.astype(np.float32)
    valid = valid_disparity_mask(disparity)
    return np.where(valid, disparity, 0).astype(np.float32), valid


def file_size(path: str | os.PathLike) -> tuple[int, int]:
    """
    `(height, width)` of an image or disparity file, read from its header (PNG, JPEG and the other image formats,
    PFM); `.npy` and OpenEXR files are read whole.

    Raises:
        ImageFileError / DisparityFileError: the file is missing or its header is unreadable.
    """
    name, suffix = os.fspath(path), os.path.splitext(os.fspath(path))[1].lower()
    if suffix == ".pfm":
        lines = _read_bytes(path, DisparityFileError)[:256].split(b"\n", 2)
        match = _PFM_DIMENSIONS.match(lines[1]) if len(lines) > 2 else None
        if match is None:
            raise DisparityFileError(f"{name}: malformed PFM header")
        return int(match.group(2)), int(match.group(1))
    if suffix in (".npy", ".exr"):
        return read_float_disparity(path)[0].shape
    try:
        with Image.open(path) as image:
            turned = _orientation(image) in (5, 6, 7, 8)  # what read_image turns a quarter turn (TIFFs: PIL did)
            return (image.width, image.height) if turned else (image.height, image.width)
    except OSError as exc:  # PIL's UnidentifiedImageError is an OSError
        raise ImageFileError(f"{name}: not a readable image ({exc})") from None


def write_kitti_disparity(path: str | os.PathLike, disparity: np.ndarray) -> None:
    """
    Writes a (H, W) disparity map as a KITTI 16-bit PNG: `round(disparity * 256)`, clipped to 65535.

    Unknown pixels (NaN, zero or negative) are written as 0. Values on the 1/256 grid up to 255.99 round-trip exactly
    through [`read_kitti_disparity`]; larger ones (and +inf) are clipped to [`KITTI_MAX_DISPARITY`], with a warning
    that names the file and counts the pixels (PFM and `.npy` files keep every value).
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"write_kitti_disparity expects an array of shape (H, W), got {disparity.shape}")
    if os.path.splitext(os.fspath(path))[1].lower() != ".png":
        raise ValueError(f"{os.fspath(path)}: a KITTI disparity map must be written as .png")
    scaled = np.nan_to_num(disparity * KITTI_DISPARITY_SCALE, nan=0.0, posinf=np.inf, neginf=0.0)
    clipped = int(np.count_nonzero(np.round(scaled) > 65535))
    if clipped:
        logger.warning(
            "%s: %d pixel(s) above %.3f px clipped to it, the largest disparity of the KITTI 16-bit PNG format "
            "(a PFM or .npy file keeps them)",
            os.fspath(path),
            clipped,
            KITTI_MAX_DISPARITY,
        )
    encoded = np.clip(np.round(scaled), 0, 65535).astype(np.uint16)
    ok, data = cv2.imencode(".png", encoded)
    if not ok:
        raise OSError(f"{os.fspath(path)}: PNG encoding failed")
    with open(path, "wb") as file:
        file.write(data.tobytes())


SIXTEEN_BIT_SUFFIXES = (".png", ".tif", ".tiff")
"""The image formats [`write_image`] writes 16-bit images in (OpenCV cuts them to 8 bits in the others)."""


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """
    Writes a (H, W) gray or (H, W, 3) RGB image, uint8 or uint16, in the format of `path`'s suffix and at its bit
    depth: [`read_image`] with `keep_depth` reads a PNG back as the same array. It writes `path` itself: wrap it in
    [`write_atomically`] for an output a killed run must not leave half-written.

    Raises:
        ValueError: `image` is not such an array, `path`'s suffix is no format OpenCV writes, or `image` is 16-bit and
            `path` not a PNG or TIFF.
        OSError: the image cannot be encoded in that format, or the file cannot be written (the message names it).
    """
    image, suffix = np.asarray(image), os.path.splitext(os.fspath(path))[1].lower()
    if image.dtype not in (np.uint8, np.uint16) or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(
            f"write_image expects a (H, W) or (H, W, 3) uint8 or uint16 array, got {image.dtype} {image.shape}"
        )
    if image.dtype == np.uint16 and suffix not in SIXTEEN_BIT_SUFFIXES:
        raise ValueError(
            f"{os.fspath(path)}: a {suffix or 'suffix-less'} file holds 8 bits; write 16-bit images as .png or .tif"
        )
    if not cv2.haveImageWriter(f"image{suffix}"):
        raise ValueError(f"{os.fspath(path)}: OpenCV writes no {suffix or 'suffix-less'} images")
    ok, data = cv2.imencode(suffix, cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image)
    if not ok:
        raise OSError(f"{os.fspath(path)}: {suffix} encoding failed")
    with open(path, "wb") as file:
        file.write(data.tobytes())


def partial_path(path: str | os.PathLike, pid: int | None = None) -> Path:
    """The hidden name [`write_atomically`] writes `path` at first: `.<stem>.partial-<pid><suffix>` beside it."""
    path = Path(path)
    return path.with_name(f".{path.stem}.partial-{os.getpid() if pid is None else pid}{path.suffix}")


def write_atomically(path: str | os.PathLike, write: Callable[[Path], object]) -> None:
    """
    Writes `path` by `write(temporary)` at a hidden name beside it with the same suffix ([`partial_path`]), then
    renames it into place: a run killed while writing leaves no half-written file under the final name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = partial_path(path)
    try:
        write(temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def process_runs(pid: int) -> bool:
    """Whether a process of this id runs on this machine (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_partial_files(path: str | os.PathLike) -> None:
    """
    Removes the temporary files of `path` that [`write_atomically`] left behind in a killed run: those of processes
    that no longer run, so that a run beside this one, writing into the same folder, keeps its own.
    """
    path = Path(path)
    prefix = f".{path.stem}.partial-"
    for stale in path.parent.glob(f"{glob.escape(prefix)}*{glob.escape(path.suffix)}"):
        pid = stale.name[len(prefix) : len(stale.name) - len(path.suffix)]
        if not (pid.isdigit() and process_runs(int(pid))):
            stale.unlink(missing_ok=True)


__all__ = [
    "IMAGE_SUFFIXES",
    "KITTI_MAX_DISPARITY",
    "SIXTEEN_BIT_SUFFIXES",
    "DisparityFileError",
    "ImageFileError",
    "ImageWarning",
    "file_size",
    "read_float_disparity",
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "partial_path",
    "process_runs",
    "remove_partial_files",
    "write_atomically",
    "write_image",
    "write_kitti_disparity",
    "write_pfm",
]
