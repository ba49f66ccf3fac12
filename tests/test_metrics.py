"""EPE, D1 and bad-pixel rates: KITTI devkit definitions, the released `>=` variant, pooling and bad values."""

from __future__ import annotations

import math

import pytest
import torch

from vitas_hf.metrics import StereoMetrics

# gt: three valid pixels (errors 0.5, 3.5, 5.0), one unknown (0) and one beyond max_disparity (200 >= 192).
TARGET = torch.tensor([[[10.0, 20.0, 100.0, 0.0, 200.0]]])
PREDICTION = torch.tensor([[[10.5, 23.5, 105.0, 50.0, 0.0]]])
NOC = torch.tensor([[[True, False, True, True, True]]])


def test_kitti_devkit_definitions_on_a_hand_computed_image():
    (image,) = StereoMetrics().update(PREDICTION, TARGET, noc_valid=NOC)
    assert image["epe_all"] == pytest.approx(3.0)
    assert image["d1_all"] == pytest.approx(100 / 3)  # 3.5 > 3 and > 1.0; 5.0 is not > 5% of 100
    assert [image[f"bad_{t}_all"] for t in (1, 2, 3, 4, 5)] == pytest.approx([200 / 3] * 3 + [100 / 3, 0.0])
    assert image["epe_noc"] == pytest.approx(2.75)
    assert image["bad_1_noc"] == pytest.approx(50.0) and image["d1_noc"] == pytest.approx(0.0)


def test_inclusive_thresholds_of_the_released_code():
    (image,) = StereoMetrics(inclusive_thresholds=True).update(PREDICTION, TARGET)
    assert image["d1_all"] == pytest.approx(200 / 3)
    assert image["bad_5_all"] == pytest.approx(100 / 3)


def test_max_disparity_is_configurable_and_bad_ground_truth_never_counts():
    (image,) = StereoMetrics(max_disparity=None).update(PREDICTION, TARGET)
    assert image["epe_all"] == pytest.approx((0.5 + 3.5 + 5.0 + 200.0) / 4)
    target = torch.tensor([[float("nan"), float("inf"), -1.0, 4.0]])
    (image,) = StereoMetrics().update(torch.zeros(1, 4), target)
    assert image["epe_all"] == pytest.approx(4.0)
    (image,) = StereoMetrics().update(torch.zeros(1, 4), target, valid=torch.tensor([[True, True, True, False]]))
    assert math.isnan(image["epe_all"])  # no valid pixel left


def test_nan_predictions_count_as_errors():
    prediction = torch.tensor([[[float("nan"), 20.0, float("inf")]]])
    (image,) = StereoMetrics().update(prediction, torch.tensor([[[10.0, 20.0, 30.0]]]))
    assert math.isnan(image["epe_all"])
    assert image["bad_1_all"] == pytest.approx(200 / 3) and image["d1_all"] == pytest.approx(200 / 3)


def test_pooled_metrics_differ_from_the_mean_of_images():
    metrics = StereoMetrics()
    target = torch.full((1, 2, 2), 10.0)
    metrics.update(torch.tensor([[[14.0, 0.0], [0.0, 0.0]]]), torch.tensor([[[10.0, 0.0], [0.0, 0.0]]]))
    metrics.update(target.clone(), target)  # perfect, no noc mask
    metrics.update(target + 1.0, target, noc_valid=torch.ones(1, 2, 2, dtype=torch.bool))
    result = metrics.compute()
    assert result["num_images"] == 3
    assert result["epe_all"] == pytest.approx((4.0 + 0.0 + 4.0) / 9)
    assert result["image_mean_epe_all"] == pytest.approx((4.0 + 0.0 + 1.0) / 3)
    assert result["d1_all"] == pytest.approx(100 / 9) and result["image_mean_d1_all"] == pytest.approx(100 / 3)
    assert result["epe_noc"] == pytest.approx(1.0) and result["image_mean_epe_noc"] == pytest.approx(1.0)


def test_statistics_add_up_across_processes():
    single = StereoMetrics()
    single.update(PREDICTION, TARGET, noc_valid=NOC)
    single.update(PREDICTION * 2, TARGET)
    gathered = StereoMetrics()
    statistics = torch.cat(
        [
            gathered.image_statistics(PREDICTION, TARGET, noc_valid=NOC),
            gathered.image_statistics(PREDICTION * 2, TARGET),
        ]
    )
    gathered.add_statistics(statistics)
    assert gathered.compute() == pytest.approx(single.compute(), nan_ok=True)
    with pytest.raises(ValueError, match="before any update"):
        StereoMetrics().compute()
    with pytest.raises(ValueError, match="differ in shape"):
        StereoMetrics().update(PREDICTION, TARGET[..., :3])
