"""Image, PFM and KITTI disparity reading and writing: round trips, EXIF orientation, bit depths, errors."""

from __future__ import annotations

import errno
import os
import warnings
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from vitas_hf.data import (
    DisparityFileError,
    ImageFileError,
    read_image,
    read_kitti_disparity,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)
from vitas_hf.data import io as io_module
from vitas_hf.data.io import ImageWarning, file_size, write_atomically, write_image


@pytest.fixture
def rgb() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)


def test_read_image_returns_rgb(tmp_path, rgb):
    cv2.imwrite(str(tmp_path / "image.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    image = read_image(tmp_path / "image.png")
    assert image.dtype == np.uint8 and image.shape == (5, 7, 3)
    np.testing.assert_array_equal(image, rgb)


def test_read_image_grayscale_repeats_to_three_channels(tmp_path, rgb):
    cv2.imwrite(str(tmp_path / "gray.png"), rgb[:, :, 0])
    image = read_image(tmp_path / "gray.png")
    assert image.shape == (5, 7, 3)
    for channel in range(3):
        np.testing.assert_array_equal(image[:, :, channel], rgb[:, :, 0])


def test_read_image_drops_alpha(tmp_path, rgb):
    alpha = np.full((5, 7, 1), 17, dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "rgba.png"), np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), alpha], axis=2))
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png"), rgb)


def test_read_image_scales_16_bit_to_8_bit(tmp_path, rgb):
    cv2.imwrite(str(tmp_path / "deep.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    np.testing.assert_array_equal(read_image(tmp_path / "deep.png"), rgb)


def test_read_image_errors_name_the_file(tmp_path):
    with pytest.raises(ImageFileError, match="missing.png"):
        read_image(tmp_path / "missing.png")
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(ImageFileError, match="corrupt.png: not a decodable image"):
        read_image(corrupt)
    with pytest.raises(ImageFileError, match="empty.png"):
        (tmp_path / "empty.png").write_bytes(b"")
        read_image(tmp_path / "empty.png")


@pytest.mark.parametrize("shape", [(1, 1), (4, 9), (9, 4, 3)])
def test_pfm_round_trip_is_exact(tmp_path, shape):
    array = np.random.default_rng(1).normal(scale=50, size=shape).astype(np.float32)
    array.flat[0] = np.inf
    write_pfm(tmp_path / "map.pfm", array)
    loaded = read_pfm(tmp_path / "map.pfm")
    assert loaded.dtype == np.float32 and loaded.shape == shape
    np.testing.assert_array_equal(loaded, array)


@pytest.mark.parametrize("byte_order, scale", [("<f4", b"-1.0"), (">f4", b"1.0")])
def test_pfm_is_stored_bottom_up_and_scale_sign_is_the_byte_order(tmp_path, byte_order, scale):
    rows = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=np.float32)
    path = tmp_path / "map.pfm"
    path.write_bytes(b"Pf\n2 3\n" + scale + b"\n" + rows[::-1].astype(byte_order).tobytes())
    np.testing.assert_array_equal(read_pfm(path), rows)


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"P6\n2 2\n255\n" + bytes(12), "not a PFM file"),
        (b"Pf\n2 x\n-1.0\n" + bytes(16), "malformed PFM size line"),
        (b"Pf\n2 2\nscale\n" + bytes(16), "malformed PFM scale line"),
        (b"Pf\n2 2\n0\n" + bytes(16), "PFM scale is 0"),
        (b"Pf\n2 2\n-1.0\n" + bytes(15), r"truncated PFM data \(15 bytes, expected 16\)"),
        (b"Pf\n2 2\n", "truncated PFM header"),
    ],
)
def test_read_pfm_malformed_files(tmp_path, content, problem):
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(DisparityFileError, match=f"bad.pfm: {problem}"):
        read_pfm(path)


def test_read_pfm_missing_file(tmp_path):
    with pytest.raises(DisparityFileError, match="missing.pfm: cannot be read"):
        read_pfm(tmp_path / "missing.pfm")


def test_write_pfm_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"\(2, 2, 2\)"):
        write_pfm(tmp_path / "bad.pfm", np.zeros((2, 2, 2)))


def test_kitti_round_trip_is_exact_on_the_1_256_grid(tmp_path):
    disparity = np.random.default_rng(2).integers(1, 65536, (6, 11)) / 256.0
    disparity[0, 0] = 0.0
    write_kitti_disparity(tmp_path / "disp.png", disparity)
    loaded, valid = read_kitti_disparity(tmp_path / "disp.png")
    assert loaded.dtype == np.float32 and valid.dtype == np.bool_
    np.testing.assert_array_equal(loaded, disparity.astype(np.float32))
    np.testing.assert_array_equal(valid, disparity > 0)


def test_write_kitti_disparity_invalid_values_become_zero_and_large_values_clip(tmp_path):
    disparity = np.array([[np.nan, -3.0, 0.0, 1000.0, np.inf, 1.5]])
    write_kitti_disparity(tmp_path / "disp.png", disparity)
    encoded = cv2.imread(str(tmp_path / "disp.png"), cv2.IMREAD_UNCHANGED)
    assert encoded.dtype == np.uint16
    np.testing.assert_array_equal(encoded, [[0, 0, 0, 65535, 65535, 384]])
    _, valid = read_kitti_disparity(tmp_path / "disp.png")
    np.testing.assert_array_equal(valid, [[False, False, False, True, True, True]])


def test_read_kitti_disparity_rejects_8_bit_png(tmp_path):
    cv2.imwrite(str(tmp_path / "disp.png"), np.zeros((3, 3), dtype=np.uint8))
    with pytest.raises(DisparityFileError, match="disp.png: not a KITTI disparity map.*uint8"):
        read_kitti_disparity(tmp_path / "disp.png")


def test_read_kitti_disparity_rejects_truncated_png(tmp_path):
    write_kitti_disparity(tmp_path / "disp.png", np.ones((8, 8)))
    data = (tmp_path / "disp.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(DisparityFileError, match="cut.png: not a decodable image"):
        read_kitti_disparity(tmp_path / "cut.png")


def test_write_kitti_disparity_rejects_other_extensions(tmp_path):
    with pytest.raises(ValueError, match=r"disp.jpg: .* \.png"):
        write_kitti_disparity(tmp_path / "disp.jpg", np.ones((2, 2)))


def test_write_kitti_disparity_warns_how_many_pixels_it_clips(tmp_path, caplog):
    with caplog.at_level("WARNING", logger="vitas_hf.data.io"):
        write_kitti_disparity(tmp_path / "fits.png", np.array([[0.0, 255.99, 255.996]]))
        assert not caplog.records
        write_kitti_disparity(tmp_path / "clips.png", np.array([[256.0, 300.0, np.inf, 255.0, np.nan]]))
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert str(tmp_path / "clips.png") in message and "3 pixel(s) above 255.996 px clipped" in message


@pytest.mark.parametrize("suffix", [".jpg", ".tif", ".webp"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_read_image_turns_an_image_upright_by_its_exif_orientation_as_pil_does(tmp_path, orientation, suffix):
    stored = np.zeros((40, 64, 3), np.uint8)
    stored[:8, :16] = (255, 0, 0)  # a red top-left corner and a green strip down the left: every turn differs
    stored[:, :4, 1] = 255
    exif = Image.Exif()
    exif[0x0112] = orientation
    path = tmp_path / f"turned{suffix}"
    Image.fromarray(stored).save(path, exif=exif, quality=95)
    with Image.open(path) as image:
        upright = np.asarray(ImageOps.exif_transpose(image).convert("RGB"))
    assert upright.shape[:2] == ((40, 64) if orientation < 5 else (64, 40))  # the reference does turn it
    image = read_image(path)
    assert image.shape == upright.shape and np.abs(image.astype(int) - upright).max() <= 2  # two JPEG decoders
    assert read_image(path, keep_depth=True).shape == upright.shape
    assert file_size(path) == upright.shape[:2]


def test_read_image_turns_a_png_by_its_exif_chunk(tmp_path, rgb):
    exif = Image.Exif()
    exif[0x0112] = 8
    Image.fromarray(rgb).save(tmp_path / "turned.png", exif=exif)
    np.testing.assert_array_equal(read_image(tmp_path / "turned.png"), np.rot90(rgb))
    assert file_size(tmp_path / "turned.png") == (7, 5)


def test_read_image_keep_depth_keeps_16_bits_and_gray_and_drops_alpha_with_a_warning(tmp_path, rgb):
    deep = np.random.default_rng(1).integers(0, 65536, (5, 7), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    image = read_image(tmp_path / "deep.png", keep_depth=True)
    assert image.dtype == np.uint16 and image.shape == (5, 7)
    np.testing.assert_array_equal(image, deep)
    alpha = np.full((5, 7, 1), 17, dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "rgba.png"), np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), alpha], axis=2))
    with pytest.warns(ImageWarning, match=r"rgba.png: its alpha channel is dropped$"):
        np.testing.assert_array_equal(read_image(tmp_path / "rgba.png", keep_depth=True), rgb)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the model's reading drops alpha as documented, without a word
        read_image(tmp_path / "rgba.png")


@pytest.mark.parametrize("shape, dtype", [((5, 7), np.uint8), ((5, 7), np.uint16), ((5, 7, 3), np.uint16)])
def test_write_image_keeps_bit_depth_and_channels(tmp_path, shape, dtype):
    image = np.random.default_rng(2).integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    write_image(tmp_path / "image.png", image)
    read = read_image(tmp_path / "image.png", keep_depth=True)
    assert read.dtype == dtype and read.shape == shape
    np.testing.assert_array_equal(read, image)
    write_image(tmp_path / "image.tif", image)
    np.testing.assert_array_equal(read_image(tmp_path / "image.tif", keep_depth=True), image)


def test_write_image_refuses_what_it_would_write_wrong(tmp_path):
    with pytest.raises(ValueError, match=r"deep.jpg: a .jpg file holds 8 bits; write 16-bit images as .png or .tif"):
        write_image(tmp_path / "deep.jpg", np.zeros((2, 2), np.uint16))
    with pytest.raises(ValueError, match=r"image.xyz: OpenCV writes no .xyz images"):
        write_image(tmp_path / "image.xyz", np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match=r"uint8 or uint16 array, got float32 \(2, 2\)"):
        write_image(tmp_path / "image.png", np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"got uint8 \(2, 2, 4\)"):
        write_image(tmp_path / "image.png", np.zeros((2, 2, 4), np.uint8))
    assert list(tmp_path.iterdir()) == []


class FillingFile:
    """A file on a disk that fills up: the first half of what is written reaches it, then ENOSPC."""

    written: list[Path] = []

    def __init__(self, path, mode):
        self.file = open(path, mode)  # closed by __exit__
        FillingFile.written.append(Path(path))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()

    def write(self, data):
        self.file.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs Linux's /dev/full")
def test_write_image_on_a_full_disk_raises_and_leaves_no_file_under_the_final_name(tmp_path, monkeypatch):
    (tmp_path / "full.png").symlink_to("/dev/full")  # every write to it fails as on a full disk
    with pytest.raises(OSError, match="No space left on device"):
        write_image(tmp_path / "full.png", np.zeros((2, 2), np.uint8))
    monkeypatch.setattr(io_module, "open", FillingFile, raising=False)
    with pytest.raises(OSError, match="No space left on device"):
        write_atomically(tmp_path / "image.png", partial(write_image, image=np.zeros((2, 2), np.uint8)))
    monkeypatch.undo()
    assert FillingFile.written and FillingFile.written[0].name.startswith(".image.partial-")  # half a file was there
    assert sorted(path.name for path in tmp_path.iterdir()) == ["full.png"]
    (tmp_path / "folder.png").mkdir()
    with pytest.raises(IsADirectoryError):
        write_image(tmp_path / "folder.png", np.zeros((2, 2), np.uint8))
