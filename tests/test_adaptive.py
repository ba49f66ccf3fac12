"""Adaptive compute on every back end (tiny random-init models): `num_iterations="auto"` stops each pair of a batch on
its own once its update is small, finished pairs leave the batch, `initial_disparity` warm-starts the recurrence, and
the video helper falls back to a cold start on a scene cut. The fixed count stays bit for bit what it was (and the
parity tests hold it to the released code)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers import random_pair, tiny_backend_model
from vitas_hf import StereoMatchingPipeline, VideoWarmStart
from vitas_hf.backends.base import RefinementStop, keep, update_size, warm_start_at
from vitas_hf.configuration_vitastereo import BACKENDS

MAX_ITERATIONS = {"igev": 2, "gmstereo": 2, "crestereo": 4}
"""Few steps: a random-init model's updates are large, so a pair run alone drifts from the same pair in a batch
(batch-size dependent kernels) the more steps it runs."""


def _model(backend: str):
    # GMStereo's refinement loop is optional; the loop is what `auto` stops
    extra = {"gmstereo_regression_refinement": True} if backend == "gmstereo" else {}
    return tiny_backend_model(backend, **extra)


def _two_different_pairs():
    left, right = random_pair(2, 64, 128)
    left[1], right[1] = left[1].flip(-1), right[1].flip(-1)  # another scene for the second pair
    return left, right


def test_update_size_is_a_high_percentile_of_the_larger_component():
    delta = torch.zeros(2, 2, 10, 10)
    delta[0, 0, :, :5] = -3.0  # half the pixels move 3 px
    delta[1, 1, 0, 0] = 50.0  # one outlier
    assert update_size(delta).tolist() == pytest.approx([3.0, 0.0])


def test_warm_start_at_scales_to_the_working_resolution():
    disparity = torch.full((1, 64, 128), 20.0)
    assert torch.equal(warm_start_at(disparity, (16, 32)), torch.full((1, 1, 16, 32), 5.0))
    working = torch.rand(2, 16, 32) * 8  # a map of the working size comes back as it is
    assert torch.equal(warm_start_at(working, (16, 32)), working[:, None])


def test_refinement_stop_drops_converged_pairs_and_counts_steps():
    stop = RefinementStop(3, num_iterations=4, tolerance=1.0)
    small, large = torch.full((1, 1, 4, 4), 0.1), torch.full((1, 1, 4, 4), 2.0)
    stopping = stop.step(0, torch.cat((large, small, large)), scale=4.0)  # 8, 0.4, 8 px
    assert stopping.tolist() == [False, True, False]
    stop.finish(stopping, torch.full((1, 8, 8), 1.0), torch.full((1, 2, 2), 0.1))
    assert stop.active.tolist() == [0, 2]
    assert stop.step(1, torch.cat((large, large)), scale=4.0) is None
    stopping = stop.step(2, torch.cat((small, large)), scale=4.0)
    stop.finish(stopping, torch.full((1, 8, 8), 2.0), torch.full((1, 2, 2), 0.2))
    stopping = stop.step(3, large, scale=4.0)  # the last step stops the rest
    stop.finish(stopping, torch.full((1, 8, 8), 3.0), torch.full((1, 2, 2), 0.3))
    assert stop.done
    assert stop.iterations_used.tolist() == [3, 1, 4]
    assert stop.final[:, 0, 0].tolist() == [2.0, 1.0, 3.0]
    assert stop.final_working[:, 0, 0].tolist() == pytest.approx([0.2, 0.1, 0.3])
    assert stop.first_update.tolist() == pytest.approx([8.0, 0.4, 8.0])
    assert torch.equal(keep(torch.arange(3), torch.tensor([True, False, True])), torch.tensor([0, 2]))


class _FixedCountLoop(torch.nn.Module):
    """The fixed-count bookkeeping of a back end's loop alone: (B, 1, h, w) -> the final and working maps."""

    def forward(self, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        stop = RefinementStop(disparity.shape[0], num_iterations=2)
        for iteration in range(2):
            disparity = disparity + 1
            stopping = stop.step(iteration, disparity, scale=4.0)
            if stopping is not None:
                stop.finish(stopping, disparity.repeat_interleave(4, -1).repeat_interleave(4, -2), disparity[:, 0])
        return stop.final, stop.final_working


def test_the_fixed_count_loop_exports_with_a_dynamic_batch():
    """The bookkeeping decides without comparing sizes, so a traced batch stays symbolic (torch.export)."""
    batch = torch.export.Dim("batch", min=1, max=8)
    program = torch.export.export(_FixedCountLoop(), (torch.zeros(2, 1, 4, 4),), dynamic_shapes=({0: batch},))
    final, working = program.module()(torch.zeros(3, 1, 4, 4))
    assert final.shape == (3, 1, 16, 16) and torch.equal(working, torch.full((3, 4, 4), 2.0))


@pytest.mark.parametrize("backend", BACKENDS)
@torch.no_grad()
def test_auto_at_zero_tolerance_is_the_fixed_count(backend):
    model = _model(backend)
    left, right = _two_different_pairs()
    steps = MAX_ITERATIONS[backend]
    fixed = model(left, right, num_iterations=steps)
    auto = model(left, right, num_iterations="auto", max_iterations=steps, tolerance=0.0)
    assert fixed.iterations_used is None and fixed.first_update is None
    assert torch.equal(auto.predicted_disparity, fixed.predicted_disparity)
    assert auto.iterations_used.tolist() == [steps, steps]
    assert auto.first_update.shape == (2,) and (auto.first_update > 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
@torch.no_grad()
def test_pairs_of_a_batch_stop_at_their_own_iteration(backend):
    model = _model(backend)
    left, right = _two_different_pairs()
    steps = MAX_ITERATIONS[backend]
    # between the two pairs' first updates: one stops after its first step (the coarsest cascade's, for CREStereo)
    first_update = model(left, right, num_iterations="auto", max_iterations=steps, tolerance=0.0).first_update
    assert first_update[0] != first_update[1]
    tolerance = first_update.mean().item()
    batch_sizes = []
    update_block = model.backend.refine if backend == "gmstereo" else model.backend.update_block
    hook = update_block.register_forward_pre_hook(lambda _, args: batch_sizes.append(len(args[-1])))
    auto = model(left, right, num_iterations="auto", max_iterations=steps, tolerance=tolerance)
    hook.remove()
    assert 1 in batch_sizes  # the finished pair left the batch: the other's later steps ran alone
    if backend != "crestereo":  # its iterations_used counts the 1/4 cascade, which both pairs may run in full
        assert sorted(auto.iterations_used.tolist()) == [1, steps]
    for index in range(2):
        alone = model(
            left[index : index + 1],
            right[index : index + 1],
            num_iterations="auto",
            max_iterations=steps,
            tolerance=tolerance,
        )
        assert alone.iterations_used.item() == auto.iterations_used[index].item()
        torch.testing.assert_close(alone.predicted_disparity[0], auto.predicted_disparity[index], rtol=1e-3, atol=0.1)
        # each pair's working-scale map is its own too, a quarter of the input's size
        assert auto.working_disparity.shape == (2, 16, 32)
        torch.testing.assert_close(alone.working_disparity[0], auto.working_disparity[index], rtol=1e-3, atol=0.1)


@pytest.mark.parametrize("backend", BACKENDS)
@torch.no_grad()
def test_a_warm_start_from_the_working_disparity_continues_at_the_working_scale(backend):
    model = _model(backend)
    left, right = _two_different_pairs()
    first = model(left, right, num_iterations=MAX_ITERATIONS[backend])
    assert model(left, right, output_disparity_predictions=True).working_disparity is None  # the training path's
    working = first.working_disparity
    assert working.shape == (2, 64 // model.backend.working_scale, 128 // model.backend.working_scale)
    # at the working scale in its own pixels, or repeated over the input pixels it stands for: the same start
    from_working = model(left, right, initial_disparity=working)
    repeated = working.repeat_interleave(4, 1).repeat_interleave(4, 2) * 4
    torch.testing.assert_close(  # up to the rounding of the two averages (GMStereo, CREStereo start coarser)
        from_working.predicted_disparity,
        model(left, right, initial_disparity=repeated).predicted_disparity,
        rtol=1e-3,
        atol=0.1,
    )
    assert not torch.allclose(from_working.predicted_disparity, model(left, right).predicted_disparity)
    with pytest.raises(ValueError, match=r"or \(2, 16, 32\) at the back end's working scale 1/4"):
        model(left, right, initial_disparity=working[:, :8])


@pytest.mark.parametrize("backend", BACKENDS)
@torch.no_grad()
def test_initial_disparity_starts_the_recurrence(backend):
    model = _model(backend)
    left, right = _two_different_pairs()
    cold = model(left, right).predicted_disparity
    start = torch.full((2, 64, 128), 12.0)
    warm = model(left, right, initial_disparity=start)
    assert warm.first_update.shape == (2,)
    assert not torch.allclose(warm.predicted_disparity, cold)
    other = model(left, right, initial_disparity=start * 2).predicted_disparity
    assert not torch.allclose(warm.predicted_disparity, other)
    # each pair's warm start is its own
    first = model(left[:1], right[:1], initial_disparity=start[:1]).predicted_disparity
    torch.testing.assert_close(first[0], warm.predicted_disparity[0], rtol=1e-3, atol=0.1)


@torch.no_grad()
def test_crestereo_warm_start_from_zero_is_its_cold_start():
    model = _model("crestereo")
    left, right = _two_different_pairs()
    cold = model(left, right).predicted_disparity
    warm = model(left, right, initial_disparity=torch.zeros(2, 64, 128)).predicted_disparity
    torch.testing.assert_close(warm, cold)


@torch.no_grad()
def test_model_refuses_bad_adaptive_arguments(model):
    left, right = random_pair()
    with pytest.raises(ValueError, match='num_iterations="auto" is for inference'):
        model(left, right, num_iterations="auto", output_disparity_predictions=True)
    with pytest.raises(ValueError, match='go with num_iterations="auto"'):
        model(left, right, num_iterations=2, tolerance=0.5)
    with pytest.raises(ValueError, match='a number or "auto"'):
        model(left, right, num_iterations="fast")
    with pytest.raises(ValueError, match="tolerance must be a non-negative"):
        model(left, right, num_iterations="auto", tolerance=-1.0)
    with pytest.raises(ValueError, match="max_iterations must be at least 1"):
        model(left, right, num_iterations="auto", max_iterations=0)
    with pytest.raises(ValueError, match=r"initial_disparity must have shape \(batch_size, height, width\)"):
        model(left, right, initial_disparity=torch.zeros(1, 32, 64))
    with pytest.raises(ValueError, match="initial_disparity must be finite"):
        model(left, right, initial_disparity=torch.full((1, 64, 128), float("nan")))


def _images(seed: int, height: int = 60, width: int = 120) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    return left, np.roll(left, -4, axis=1)


def test_pipeline_takes_auto_and_a_warm_start_at_the_original_size(model):
    stereo = StereoMatchingPipeline(model=model, dtype="float32")
    left, right = _images(0)
    auto = stereo((left, right), num_iterations="auto", max_iterations=3, tolerance=0.0)
    assert auto["iterations_used"] == 3 and auto["first_update"] > 0
    assert "iterations_used" not in stereo((left, right))
    previous = auto["predicted_disparity"]
    warm = stereo([(left, right)] * 2, initial_disparity=[previous, previous * 0], max_size=96)
    assert warm[0]["predicted_disparity"].shape == previous.shape and "first_update" in warm[0]
    assert not torch.allclose(warm[0]["predicted_disparity"], warm[1]["predicted_disparity"])
    with pytest.raises(ValueError, match="initial_disparity 0 has shape"):
        stereo((left, right), initial_disparity=previous[:10])
    # the working-scale map of a 60 x 120 pair (padded to 64 x 128): 15 x 30 of the 16 x 32 cells, each repeated
    # over its 4 x 4 input pixels, so that the back end's average gives it back
    working = auto["working_disparity"]
    assert working.shape == (15, 30)
    inputs = stereo.preprocess({"pairs": [(left, right)], "initial_disparity": [working]})
    assert inputs["initial_disparity"].shape == (1, 64, 128)
    restored = warm_start_at(inputs["initial_disparity"], (16, 32))[0, 0, :15, :30]
    torch.testing.assert_close(restored, working)
    resumed = stereo((left, right), initial_disparity=working, num_iterations="auto", max_iterations=3)
    assert resumed["predicted_disparity"].shape == (60, 120) and "first_update" in resumed
    with pytest.raises(ValueError, match=r"its pair is 60x120, or 15x30 \(a previous working_disparity\)"):
        stereo((left, right), initial_disparity=working[:10])
    with pytest.raises(ValueError, match="initial_disparity and lr_check do not go together"):
        stereo((left, right), initial_disparity=previous, lr_check=True)
    with pytest.raises(ValueError, match="Got 1 initial_disparity maps for 2 pairs"):
        stereo([(left, right)] * 2, initial_disparity=[previous])


def test_coarse_to_fine_warm_starts_the_full_size_pass_from_the_coarse_answer(model):
    stereo = StereoMatchingPipeline(model=model, dtype="float32")
    left, right = _images(2, height=96, width=160)
    coarse = stereo((left, right), resize_scale=0.5)["predicted_disparity"]
    expected = stereo((left, right), initial_disparity=coarse, num_iterations="auto", max_iterations=2)
    result = stereo((left, right), coarse_to_fine=0.5, num_iterations="auto", max_iterations=2)
    assert result["predicted_disparity"].shape == (96, 160)
    assert torch.equal(result["predicted_disparity"], expected["predicted_disparity"])
    assert result["iterations_used"] == expected["iterations_used"]
    batch = stereo([(left, right), _images(3, height=64, width=128)], coarse_to_fine=0.5, batch_size=2)
    assert [tuple(result["predicted_disparity"].shape) for result in batch] == [(96, 160), (64, 128)]
    assert all("first_update" in result for result in batch)  # both warm-started
    for options, message in (
        ({"coarse_to_fine": 1.0}, "coarse_to_fine must be a scale between 0 and 1"),
        ({"coarse_to_fine": 0.5, "initial_disparity": coarse}, "coarse_to_fine and initial_disparity"),
        ({"coarse_to_fine": 0.5, "lr_check": True}, "coarse_to_fine and lr_check"),
        ({"coarse_to_fine": 0.5, "max_size": 64}, "coarse_to_fine does not go with max_size"),
    ):
        with pytest.raises(ValueError, match=message):
            stereo((left, right), **options)


def test_video_warm_start_falls_back_to_a_cold_start_on_a_scene_cut(model):
    stereo = StereoMatchingPipeline(model=model, dtype="float32")
    frame, cut = _images(0), _images(1)
    cold_cut = stereo(cut)["predicted_disparity"]

    unguarded = VideoWarmStart(scene_cut=None)
    assert unguarded(stereo, *frame)["warm_start"] is False  # the first frame has nothing to start from
    kept = unguarded(stereo, *cut)
    assert kept["warm_start"] is True and not torch.allclose(kept["predicted_disparity"], cold_cut)
    assert unguarded.previous is kept["working_disparity"]  # the next frame continues at the working scale

    guarded = VideoWarmStart(scene_cut=0.0)  # every first update is larger: every warm start counts as a cut
    guarded(stereo, *frame)
    fallback = guarded(stereo, *cut)
    assert fallback["warm_start"] is False
    assert torch.equal(fallback["predicted_disparity"], cold_cut)

    generous = VideoWarmStart(scene_cut=float("inf"))
    generous(stereo, *frame)
    assert generous(stereo, *cut)["warm_start"] is True
    generous.reset()
    assert generous(stereo, *cut)["warm_start"] is False
    with pytest.raises(ValueError, match="scene_cut must be a non-negative"):
        VideoWarmStart(scene_cut=-1.0)
