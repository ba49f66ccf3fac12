"""`benchmarks/diagnose_refinement.py`, the measurements of docs/training.md's "Does the refinement learn?": the 1/4 map
it scores apart from its upsampling is the map the recurrence starts from and updates, and the truth it scores it
against is the area mean of the known ground truth."""

from __future__ import annotations

from pathlib import Path

import torch

from tests.helpers import load_script, tiny_config
from vitas_hf import ViTAStereoModel
from vitas_hf.backends.igev.cost_volume import CombinedGeoEncodingVolume, disparity_regression

DIAGNOSIS = load_script(Path(__file__).resolve().parents[1] / "benchmarks" / "diagnose_refinement.py")


def test_the_quarter_truth_is_the_area_mean_of_fully_known_windows():
    target = torch.arange(8 * 10, dtype=torch.float32).reshape(8, 10) + 1
    target[5, 2] = 0  # unknown
    truth, known = DIAGNOSIS.quarter_truth(target, (2, 3))  # padded at the right to 12 columns
    assert truth.shape == known.shape == (2, 3)
    assert known.tolist() == [[True, True, False], [False, True, False]]
    torch.testing.assert_close(truth[0, 1], target[:4, 4:8].mean())
    torch.testing.assert_close(truth[1, 0], target[4:, :4].sum() / 15)  # the mean of the 15 known


def test_the_diagnosis_scores_the_recurrence_start_and_leaves_the_model_as_it_was():
    torch.manual_seed(0)
    model = ViTAStereoModel(tiny_config()).eval()
    scenes = DIAGNOSIS.scenes_of("eval", 2, 64, 128, 24.0)
    result = DIAGNOSIS.iteration_errors(model, scenes, num_iterations=3)
    errors = result["errors"]
    # the initial estimate is the start of the recurrence upsampled by the initial weights: the same map
    assert errors["initial, initial weights / all"] == errors["initial / all"]
    assert errors["initial / all"] != errors["update 3, initial weights / all"]
    assert list(result["quarter_map_errors"]) == ["initial", "update 1", "update 2", "update 3"]
    assert errors["true 1/4 map, bilinear upsampling / all"]["epe"] < errors["initial / all"]["epe"]
    assert [row["kind"] for row in result["per_scene"]] == [scene.kind for scene in scenes]
    # the scenes' errors, pixel-weighted, are the split's (every scene has as many known pixels here: all of them)
    torch.testing.assert_close(
        sum(row["update 3"]["epe"] for row in result["per_scene"]) / 2, errors["update 3 / all"]["epe"]
    )
    backend = model.backend
    assert not {"upsample_disparity", "initial_upsampling_weights"} & set(vars(backend))
    assert "forward" not in vars(backend.update_block.encoder) and "forward" not in vars(backend.cnet)


def test_the_lookup_evidence_scores_the_cells_whose_start_the_window_can_correct():
    torch.manual_seed(0)
    model = ViTAStereoModel(tiny_config()).eval()
    scenes = DIAGNOSIS.scenes_of("eval", 2, 64, 128, 24.0)
    evidence = DIAGNOSIS.lookup_evidence(model, scenes, num_iterations=2)
    assert evidence["cells"] > 0
    assert 1 < evidence["start error"] <= model.backend.radius  # the cells are those the window reaches
    for name in ("correlation", "geometry volume", "after the updates"):
        assert 0 <= evidence[name]["nearer"] + evidence[name]["farther"] <= 100
    # the window's best candidate is an integer disparity within the radius of the rounded start
    scores = torch.tensor([[[0.0, 3.0, 1.0]]])
    candidates = torch.tensor([[[4, 5, 6]]])
    assert DIAGNOSIS.best_in_window(scores, candidates, torch.tensor([[[True, True, True]]])).item() == 5
    assert DIAGNOSIS.best_in_window(scores, candidates, torch.tensor([[[True, False, True]]])).item() == 6
    # the back end builds its lookup and regresses its start as before once the diagnosis is done
    assert DIAGNOSIS.igev.CombinedGeoEncodingVolume is CombinedGeoEncodingVolume
    assert DIAGNOSIS.igev.disparity_regression is disparity_regression
