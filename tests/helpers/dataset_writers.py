"""Writers of tiny stereo datasets in the public layouts, for the dataset and training tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vitas_hf.data.io import write_kitti_disparity, write_pfm


def write_image(path: Path, image: np.ndarray) -> Path:
    """Writes an (H, W, 3) RGB or (H, W) image (uint8 or uint16) with OpenCV, creating its folder; returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image[..., ::-1] if image.ndim == 3 else image):
        raise OSError(f"could not write {path}")
    return path


def write_pair(left: Path, right: Path, height: int, width: int, rng: np.random.Generator, gray: bool = False):
    """A random textured pair; the right view is the left one shifted by 4 px."""
    shape = (height, width) if gray else (height, width, 3)
    image = rng.integers(0, 256, size=shape, dtype=np.uint8)
    write_image(left, image)
    write_image(right, np.roll(image, -4, axis=1))


def random_disparity(height: int, width: int, rng: np.random.Generator, density: float, max_value: float = 40.0):
    """A disparity map on KITTI's 1/256 grid in [1, max_value), 0 (unknown) outside a random `density` fraction."""
    disparity = np.round(rng.uniform(1.0, max_value, size=(height, width)) * 256) / 256
    return np.where(rng.random((height, width)) < density, disparity, 0.0).astype(np.float32)


def write_kitti(
    root: Path,
    year: int = 2015,
    num_frames: int = 4,
    height: int = 96,
    width: int = 160,
    density: float = 0.3,
    seed: int = 0,
) -> Path:
    """KITTI 2012 / 2015 training frames `000000_10.png`, ...; the noc map keeps a random 80% of the occ points."""
    left_dir, right_dir, occ_dir, noc_dir = {
        2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
        2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
    }[year]
    rng = np.random.default_rng(seed)
    training = Path(root) / "training"
    for frame in range(num_frames):
        name = f"{frame:06d}_10.png"
        write_pair(training / left_dir / name, training / right_dir / name, height, width, rng)
        disparity = random_disparity(height, width, rng, density)
        for folder in (occ_dir, noc_dir):
            (training / folder).mkdir(parents=True, exist_ok=True)
        write_kitti_disparity(training / occ_dir / name, disparity)
        write_kitti_disparity(training / noc_dir / name, np.where(rng.random(disparity.shape) < 0.8, disparity, 0))
    return Path(root)


def write_sceneflow(root: Path, height: int = 32, width: int = 48, seed: int = 0) -> Path:
    """One frame per SceneFlow subset and split (FlyingThings3D TRAIN and TEST, Driving, Monkaa), both passes."""
    rng = np.random.default_rng(seed)
    sequences = [
        "FlyingThings3D/{}/TRAIN/A/0000",
        "FlyingThings3D/{}/TEST/B/0001",
        "Driving/{}/15mm/fwd/fast",
        "Monkaa/{}/eating",
    ]
    for sequence in sequences:
        for pass_name in ("frames_finalpass", "frames_cleanpass"):
            frames = Path(root) / sequence.format(pass_name)
            write_pair(frames / "left/0006.png", frames / "right/0006.png", height, width, rng)
        disparity = Path(root) / sequence.format("disparity") / "left"
        disparity.mkdir(parents=True, exist_ok=True)
        write_pfm(disparity / "0006.pfm", random_disparity(height, width, rng, density=1.0))
    return Path(root)


def write_vkitti2(root: Path, height: int = 32, width: int = 48, seed: int = 0) -> tuple[Path, np.ndarray]:
    """One Virtual KITTI 2 frame (Scene01/clone, frame 00007); returns the root and the depth written (cm)."""
    rng = np.random.default_rng(seed)
    frames = Path(root) / "Scene01/clone/frames"
    write_pair(frames / "rgb/Camera_0/rgb_00007.jpg", frames / "rgb/Camera_1/rgb_00007.jpg", height, width, rng)
    depth = rng.integers(100, 65535, size=(height, width), dtype=np.uint16)
    depth[0, 0] = 0
    write_image(frames / "depth/Camera_0/depth_00007.png", depth)
    return Path(root), depth


def write_middlebury_scene(scene: Path, disparity_name: str, height: int = 32, width: int = 48, seed: int = 0):
    """A Middlebury-style scene folder: im0/im1, a PFM disparity with inf holes, calib.txt and mask0nocc.png."""
    rng = np.random.default_rng(seed)
    write_pair(scene / "im0.png", scene / "im1.png", height, width, rng)
    disparity = random_disparity(height, width, rng, density=1.0)
    disparity[:4] = np.inf
    write_pfm(scene / disparity_name, disparity)
    mask = np.where(rng.random((height, width)) < 0.5, 255, 128).astype(np.uint8)
    write_image(scene / "mask0nocc.png", mask)
    (scene / "calib.txt").write_text(f"cam0=[1 0 0; 0 1 0; 0 0 1]\ndoffs=0\nbaseline=100\nwidth={width}\nndisp=64\n")
    return disparity, mask


def write_folder(
    root: Path,
    stems: tuple[str, ...] = ("a", "b", "c", "d"),
    disparity_suffix: str = ".pfm",
    height: int = 32,
    width: int = 48,
    density: float = 1.0,
    disparity_scale: float = 256.0,
    valid_masks: bool = False,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """
    A dataset of one's own: `left/`, `right/`, `disparity/` (`.pfm`, `.npy` or 16-bit `.png` of disparity x
    `disparity_scale`), with `valid_masks` also `valid/` (0/255, every fourth column unknown). Returns the disparity
    maps written, by stem.
    """
    rng = np.random.default_rng(seed)
    written = {}
    for stem in stems:
        write_pair(root / "left" / f"{stem}.png", root / "right" / f"{stem}.png", height, width, rng)
        disparity = random_disparity(height, width, rng, density)
        path = root / "disparity" / f"{stem}{disparity_suffix}"
        path.parent.mkdir(parents=True, exist_ok=True)
        if disparity_suffix == ".pfm":
            write_pfm(path, disparity)
        elif disparity_suffix == ".npy":
            np.save(path, disparity)
        else:
            write_image(path, np.round(disparity * disparity_scale).astype(np.uint16))
        if valid_masks:
            mask = np.full((height, width), 255, np.uint8)
            mask[:, ::4] = 0
            write_image(root / "valid" / f"{stem}.png", mask)
        written[stem] = disparity
    return written
