"""Error maps and the comparison panel of the main job."""

from __future__ import annotations

import numpy as np
import pytest

from vitas_hf.visualization import colorize_disparity, colorize_error, comparison_panel


def test_colorize_error_scale_and_invalid_pixels():
    error = np.array([[0.0, 4.0, 8.0, 100.0, np.nan]], dtype=np.float32)
    valid = np.array([[True, True, True, True, True]])
    picture = np.asarray(colorize_error(error, max_error=8.0, valid=valid))
    assert picture.shape == (1, 5, 3)
    assert tuple(picture[0, 0]) == (0, 0, 0)  # no error: black
    assert tuple(picture[0, 2]) == tuple(picture[0, 3]) == (255, 255, 255)  # at and beyond the top: white
    assert picture[0, 1].sum() > 0 and tuple(picture[0, 1]) != (255, 255, 255)
    assert tuple(picture[0, 4]) == (0, 0, 96)  # not finite: the "unknown" colour
    hidden = np.asarray(colorize_error(error, valid=np.zeros_like(valid)))
    assert (hidden == (0, 0, 96)).all()


def test_comparison_panel_tiles_share_one_colour_scale():
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    truth = np.linspace(1, 20, 30 * 40, dtype=np.float32).reshape(30, 40)
    truth[0, 0] = np.inf
    panel = np.asarray(comparison_panel(left, truth.clip(max=20), truth, title="scores"))
    caption = 28
    assert panel.shape == (caption + 2 * (30 + caption), 2 * 40, 3)
    top = caption + caption  # below the title and the first row's captions
    np.testing.assert_array_equal(panel[top : top + 30, :40], left)
    ground_truth_tile = panel[top : top + 30, 40:]
    prediction_tile = panel[top + 30 + caption : top + 60 + caption, :40]
    np.testing.assert_array_equal(ground_truth_tile[1:], prediction_tile[1:])  # same values, same colours
    scale = float(np.percentile(truth[np.isfinite(truth)], 99))
    np.testing.assert_array_equal(prediction_tile, np.asarray(colorize_disparity(truth.clip(max=20), scale)))
    error_tile = panel[top + 30 + caption :, 40:]
    assert (error_tile[1:, :] == 0).all()  # zero error away from the unknown pixel


def test_comparison_panel_without_ground_truth_and_size_errors():
    left = np.zeros((10, 12, 3), np.uint8)
    assert np.asarray(comparison_panel(left, np.ones((10, 12)))).shape == (38, 24, 3)
    with pytest.raises(ValueError, match="differ in size"):
        comparison_panel(left, np.ones((10, 11)))
    with pytest.raises(ValueError, match="ground truth"):
        comparison_panel(left, np.ones((10, 12)), np.ones((9, 12)))
