"""The synthetic stereo scenes: ground truth proven by warping, occlusions by layer order, seeds, records."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from vitas_hf.data import synthetic
from vitas_hf.data.augmentation import StereoAugmentation
from vitas_hf.data.datasets import StereoTransform, load_stereo_records, with_stereo_transform
from vitas_hf.data.synthetic import (
    SCENE_KINDS,
    SCENE_MIXES,
    SyntheticSceneConfig,
    SyntheticStereoGenerator,
    _photo_texture,
    load_texture_photos,
    synthetic_iterable_dataset,
    synthetic_records,
)
from vitas_hf.disparity import thin_structure_mask

CONFIG = SyntheticSceneConfig(height=96, width=192, max_disparity=48.0, min_disparity_range=16.0)
SEEDS = range(4)


@pytest.fixture(scope="module")
def generator() -> SyntheticStereoGenerator:
    return SyntheticStereoGenerator(CONFIG)


def warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """The right view sampled at x - d(x, y): the left view wherever the point is seen in both."""
    height, width = disparity.shape
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return cv2.remap(right.astype(np.float32), xs - disparity, ys, cv2.INTER_LINEAR)


def interior(layers: np.ndarray, margin: int = 2) -> np.ndarray:
    """Pixels at least `margin` px away from any layer boundary (where coverage is mixed)."""
    edges = np.zeros(layers.shape, bool)
    edges[:, 1:] |= layers[:, 1:] != layers[:, :-1]
    edges[:, :-1] |= layers[:, 1:] != layers[:, :-1]
    edges[1:] |= layers[1:] != layers[:-1]
    edges[:-1] |= layers[1:] != layers[:-1]
    return ~cv2.dilate(edges.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)).astype(bool)


def kind_generator(kind: str, **changes) -> SyntheticStereoGenerator:
    """A generator of scenes of one of the `kinds` mix's kinds."""
    weights = tuple(float(name == kind) for name in SCENE_KINDS)
    return SyntheticStereoGenerator(
        dataclasses.replace(CONFIG, **(SCENE_MIXES["kinds"] | {"scene_kinds": weights} | changes))
    )


NEW_KIND_SCENES = [(kind, seed) for kind in SCENE_KINDS[1:] for seed in range(2)]


@pytest.mark.parametrize(("kind", "seed"), [("layers", seed) for seed in SEEDS] + NEW_KIND_SCENES)
def test_warping_the_right_view_reproduces_the_left_on_non_occluded_pixels(generator, kind, seed):
    scene = (generator if kind == "layers" else kind_generator(kind)).render(seed, photometric=False)
    assert scene.kind == kind
    xs = np.arange(CONFIG.width)[None, :]
    # Non-occluded, away from layer boundaries in both views, and with both bilinear taps inside the right view.
    right_interior = interior(scene.right_layers)
    right_x = np.clip(np.rint(xs - scene.disparity).astype(int), 0, CONFIG.width - 1)
    seen_interior = right_interior[np.arange(CONFIG.height)[:, None], right_x]
    check = scene.noc_valid & interior(scene.left_layers) & seen_interior & (xs - scene.disparity >= 1)
    assert check.mean() > (0.1 if kind == "thin" else 0.4)  # thin structures: boundaries everywhere
    left = scene.left.astype(np.float32)

    def warp_error(offset: float) -> np.ndarray:
        return np.abs(warp_right_to_left(scene.right, scene.disparity + offset) - left).max(-1)[check]

    error = warp_error(0.0)
    # Intensities are 0..255: what is left is bilinear resampling of the textures (larger on fine photo detail).
    assert np.median(error) <= 4.0
    if kind == "untextured":  # flat surfaces match at any offset; the exactness is checked where there is texture
        return
    # Sub-pixel exact: half a pixel either way matches clearly worse (the check has teeth; less so on the smooth far
    # backgrounds that make up most of the checked pixels of the new kinds).
    margin = 0.5 if kind == "layers" else 0.6
    assert error.mean() < margin * min(warp_error(0.5).mean(), warp_error(-0.5).mean())


@pytest.mark.parametrize("seed", SEEDS)
def test_occluded_pixels_are_covered_by_a_nearer_layer_in_the_right_view(generator, seed):
    scene = generator.render(seed, photometric=False)
    height, width = scene.disparity.shape
    right_x = np.rint(np.arange(width)[None, :] - scene.disparity).astype(int)
    inside = right_x >= 0
    seen = scene.right_layers[np.arange(height)[:, None], np.clip(right_x, 0, width - 1)]
    # Away from layer boundaries in both views (where the nearest pixel may fall on either side of an edge, and a
    # structure thinner than a pixel can reach coverage 0.5 in one view only).
    clear = interior(scene.right_layers)[np.arange(height)[:, None], np.clip(right_x, 0, width - 1)]
    clear &= interior(scene.left_layers)
    occluded = inside & ~scene.noc_valid & clear
    assert occluded.any()
    # Layers are numbered in painting order, far to near: an occluder is always painted after (in front of) the
    # layer it hides.
    assert (seen[occluded] > scene.left_layers[occluded]).all()
    assert (seen[scene.noc_valid] == scene.left_layers[scene.noc_valid]).all()
    assert not scene.noc_valid[~inside].any()  # points that leave the right view are not "non-occluded"


def test_scenes_cover_the_disparity_range_and_are_all_valid(generator):
    maxima = []
    for seed in SEEDS:
        scene = generator.render(seed)
        assert scene.left.shape == scene.right.shape == (CONFIG.height, CONFIG.width, 3)
        assert scene.left.dtype == np.uint8 and scene.disparity.dtype == np.float32
        assert scene.valid.all()
        assert scene.disparity.min() >= 0 and scene.disparity.max() <= CONFIG.max_disparity + 1e-3
        assert len(np.unique(scene.left_layers)) > 3  # a background and several objects
        assert not np.allclose(scene.disparity, np.round(scene.disparity))  # sub-pixel, not rounded
        maxima.append(scene.disparity.max())
    assert max(maxima) > 0.6 * CONFIG.max_disparity


@pytest.mark.parametrize("seed", SEEDS)
def test_a_ground_plane_rises_towards_the_bottom_and_meets_the_background_at_its_horizon(seed):
    config = SyntheticSceneConfig(96, 192, max_disparity=48.0, min_disparity_range=16.0, num_objects=(0, 0))
    ground = SyntheticStereoGenerator(dataclasses.replace(config, ground_prob=1.0)).render(seed)
    assert set(np.unique(ground.left_layers)) == {0, 1}  # the background above a horizon, the ground below
    rows = np.flatnonzero((ground.left_layers == 1).all(axis=1))
    assert rows.size > 0 and rows[-1] == config.height - 1 and (np.diff(rows) == 1).all()
    column = ground.disparity[:, config.width // 2]
    assert (np.diff(column[rows]) > 0).all()  # nearer row by row
    horizon = rows[0]
    assert abs(column[horizon] - column[horizon - 1]) < 1.0  # a crease, not a jump
    flat = SyntheticStereoGenerator(dataclasses.replace(config, ground_prob=0.0)).render(seed)
    assert (flat.left_layers == 0).all()


def test_the_first_models_scenes_render_as_they_did(generator):
    """The `layers` scenes (the default, and the validation split of the models trained before the other kinds)
    are the same seed for seed: sums recorded with the generator before the kinds were added."""
    recorded = {0: (287909.24970436096, 6338899, 7766219), 1: (93944.50551891327, 7861233, 7603019)}
    for seed, (disparity, left, right) in recorded.items():
        scene = generator.render(seed)
        assert scene.kind == "layers" and not scene.thin_structure.any()
        assert scene.disparity.astype(np.float64).sum() == pytest.approx(disparity, rel=1e-9)
        assert (int(scene.left.astype(np.int64).sum()), int(scene.right.astype(np.int64).sum())) == (left, right)
    records = synthetic_records(None, "eval", num_samples=1, height=224, width=512, max_disparity=112)
    assert records[0]["synthetic_scene"] == (
        '{"seed": [1, 0], "config": {"height": 224, "width": 512, "max_disparity": 112.0, '
        '"min_disparity_range": 24.0}, "texture_dir": null}'
    )


def test_curved_surfaces_have_per_pixel_disparity():
    scene = kind_generator("curved").render(1, photometric=False)
    curved = 0
    rows, cols = np.mgrid[0 : CONFIG.height, 0 : CONFIG.width]
    for index in np.unique(scene.left_layers):
        region = interior(scene.left_layers == index, 1) & (scene.left_layers == index)
        if region.sum() < 50:
            continue
        design = np.stack([cols[region], rows[region], np.ones(region.sum())], 1).astype(np.float64)
        target = scene.disparity[region].astype(np.float64)
        residual = target - design @ np.linalg.lstsq(design, target, rcond=None)[0]
        curved += np.abs(residual).max() > 0.2  # no plane fits this layer's disparity
    assert curved >= 1


@pytest.mark.parametrize("seed", range(3))
def test_thin_structures_are_one_to_a_few_pixels_wide_and_nearer_than_the_background(seed):
    scene = kind_generator("thin").render(seed, photometric=False)
    thin = scene.thin_structure
    assert thin.sum() > 100
    # Strokes of 1-5 px: every thin pixel lies within 3 px of its structure's outside (a little more where strokes
    # cross or meet) ...
    for index in np.unique(scene.left_layers[thin]):
        layer = np.pad((scene.left_layers == index).astype(np.uint8), 1)  # the image's edge is no outside
        inside = cv2.distanceTransform(layer, cv2.DIST_L2, 5)[layer > 0]
        assert np.percentile(inside, 99) <= 3.0 and inside.max() <= 5.0
    # ... but they are there in both views, in front of a far background.
    assert (scene.disparity[thin].mean()) > 2 * scene.disparity[scene.left_layers == 0].mean()
    assert np.isin(scene.right_layers, np.unique(scene.left_layers[thin])).sum() > 0.5 * thin.sum()


@pytest.mark.parametrize("seed", range(3))
def test_the_loss_finds_the_thin_structures_from_the_disparity_alone(seed):
    """`thin_structure_mask`, which the loss weights, recovers the generator's own thin-structure pixels (it misses
    some where strokes cross or meet a nearer layer, and takes in a few narrow corners of other layers)."""
    scene = kind_generator("thin").render(seed, photometric=False)
    found, truth = thin_structure_mask(scene.disparity), scene.thin_structure
    assert (found & truth).sum() >= 0.9 * truth.sum()
    assert (found & truth).sum() >= 0.85 * found.sum()


def test_camera_effects_change_each_view_on_its_own_and_never_the_geometry():
    plain = kind_generator("layers", camera_effects=False)
    camera = kind_generator("layers")
    with_effects, without = camera.render(3), plain.render(3)
    np.testing.assert_array_equal(with_effects.disparity, without.disparity)
    left_change = with_effects.left.astype(np.float32) - without.left
    right_change = with_effects.right.astype(np.float32) - without.right
    assert np.abs(left_change).mean() > 1 and np.abs(right_change).mean() > 1
    assert np.abs(left_change - right_change).mean() > 1


def test_kinds_mix_draws_every_kind_and_its_evaluation_split_interleaves_held_out_seeds():
    mix = SyntheticStereoGenerator(dataclasses.replace(CONFIG, **SCENE_MIXES["kinds"]))
    kinds = [mix.scene_kind((0, index)) for index in range(200)]
    assert set(kinds) == set(SCENE_KINDS) and mix.render((0, 0)).kind == kinds[0]
    records = synthetic_records(None, "eval", num_samples=2 * len(SCENE_KINDS), scene_mix="kinds")
    frame_ids = [record["frame_id"] for record in records]
    assert frame_ids[: len(SCENE_KINDS)] == [f"eval/{kind}/000000" for kind in SCENE_KINDS]
    first_model = synthetic_records(None, "eval", num_samples=2)
    assert records[0]["synthetic_scene"] == first_model[0]["synthetic_scene"]  # the old validation scene
    assert records[len(SCENE_KINDS)]["synthetic_scene"] == first_model[1]["synthetic_scene"]
    train = synthetic_records(None, "train", num_samples=3, scene_mix="kinds")
    assert [json.loads(record["synthetic_scene"])["seed"] for record in train] == [[0, 0], [0, 1], [0, 2]]
    with pytest.raises(ValueError, match="scene mix"):
        synthetic_records(None, "eval", num_samples=1, scene_mix="planes")


def test_seeds_reproduce_and_photometry_changes_only_the_images(generator):
    first, again, other = generator.render(3), generator.render(3), generator.render(4)
    for name in ("left", "right", "disparity", "noc_valid", "left_layers"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.disparity, other.disparity)
    clean = generator.render(3, photometric=False)
    np.testing.assert_array_equal(clean.disparity, first.disparity)
    assert not np.array_equal(clean.left, first.left)
    assert not np.array_equal(clean.left - clean.right, first.left - first.right)  # each view its own camera


def test_motorcycle_is_never_a_texture(tmp_path):
    skimage_data = pytest.importorskip("skimage.data")
    motorcycle_left, motorcycle_right, _ = skimage_data.stereo_motorcycle()
    photos = load_texture_photos()
    assert photos, "scikit-image's photographs should be available in the test environment"
    for photo in photos:
        for view in (motorcycle_left, motorcycle_right):
            assert photo.shape != view.shape or not np.array_equal(photo, view)
    cv2.imwrite(str(tmp_path / "motorcycle_left.png"), motorcycle_left)
    with pytest.raises(ValueError, match="Motorcycle evaluation pair"):
        load_texture_photos(str(tmp_path))


def test_texture_folder_adds_photographs(tmp_path):
    cv2.imwrite(str(tmp_path / "wall.png"), np.full((40, 50, 3), 77, np.uint8))
    photos = load_texture_photos(str(tmp_path))
    assert len(photos) == len(load_texture_photos()) + 1
    assert photos[-1].shape == (40, 50, 3)
    with pytest.raises(ValueError, match="does not exist"):
        load_texture_photos(str(tmp_path / "missing"))


def test_gray_photos_are_found_once_per_generator_and_always_tinted(monkeypatch):
    rng = np.random.default_rng(0)
    gray = np.repeat(rng.integers(0, 256, (40, 50, 1), dtype=np.uint8), 3, axis=2)
    colour = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    measured, is_gray = [], synthetic._is_gray
    monkeypatch.setattr(synthetic, "_is_gray", lambda photo: measured.append(photo) or is_gray(photo))
    generator = SyntheticStereoGenerator(SyntheticSceneConfig(height=64, width=128), texture_photos=(gray, colour))
    assert not measured  # building the generator measures nothing
    for seed in range(4):
        generator.render(seed)
    assert 1 <= len(measured) <= 2 and len({id(photo) for photo in measured}) == len(measured)  # each photo once
    assert generator._photo_is_gray(0) and not generator._photo_is_gray(1)
    for seed in range(5):
        texture = _photo_texture(np.random.default_rng(seed), gray, (16, 16), gray=True)
        assert not np.allclose(texture[..., 0], texture[..., 1])  # each channel scaled by its own factor


def test_config_refuses_impossible_scenes():
    with pytest.raises(ValueError, match="16x16"):
        SyntheticSceneConfig(height=8)
    with pytest.raises(ValueError, match="min_disparity_range"):
        SyntheticSceneConfig(max_disparity=10.0, min_disparity_range=20.0)
    with pytest.raises(ValueError, match="texture_probs"):
        SyntheticSceneConfig(texture_probs=(1.0, 0.0))
    with pytest.raises(ValueError, match="scene_kinds"):
        SyntheticSceneConfig(scene_kinds=(0.0,) * len(SCENE_KINDS))
    with pytest.raises(ValueError, match="disparity_fraction"):
        SyntheticSceneConfig(disparity_fraction=(0.2, 0.1))


def test_records_decode_like_any_dataset_and_splits_never_share_a_scene():
    options = dict(num_samples=3, height=64, width=128, max_disparity=32.0)
    train = load_stereo_records("synthetic", None, "train", **options)
    evaluation = load_stereo_records("synthetic", None, "eval", **options)
    assert len(train) == len(evaluation) == 3
    assert train[0]["dataset"] == "synthetic" and train[0]["left_path"] is None
    transform = StereoTransform()
    train_example = transform(train[:1])
    eval_example = transform(evaluation[:1])
    assert train_example["left"][0].shape == (3, 64, 128)
    assert train_example["noc_valid"][0].dtype == torch.bool and train_example["valid"][0].all()
    assert not torch.equal(train_example["disparity"][0], eval_example["disparity"][0])
    again = StereoTransform()(train[:1])
    torch.testing.assert_close(again["left"][0], train_example["left"][0], rtol=0, atol=0)
    augmented = with_stereo_transform(train, StereoTransform(StereoAugmentation(crop_size=(48, 96)), seed=1))
    assert augmented[0]["left"].shape == (3, 48, 96)


def test_iterable_dataset_yields_rendered_scenes():
    dataset = synthetic_iterable_dataset(
        SyntheticSceneConfig(32, 64, max_disparity=16.0, min_disparity_range=8.0), 2, "eval"
    )
    examples = list(dataset)
    assert [example["frame_id"] for example in examples] == ["eval/000000", "eval/000001"]
    assert examples[0]["left"].shape == (32, 64, 3) and examples[0]["disparity"].shape == (32, 64)
