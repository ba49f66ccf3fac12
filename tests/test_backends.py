"""The back-end suite: every back end of `BACKENDS` on a tiny model fulfils the `StereoBackend` contract (builds from
its name, predicts only what inference needs, trains every parameter in a step, saves and loads exactly, gives float32
disparity from bfloat16 weights and a NaN loss without a valid pixel, declares blocks that exist); a new back end gets
these tests by adding its name there. Public head checkpoints of GMStereo and CREStereo load into theirs; 2-process
fine-tuning runs train them. Each back end's own rules and its parity with its public code are in
`test_<backend>.py` (IGEV's: `test_modeling.py`, `test_parity.py`)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from tests.helpers import BACKEND_SIZES, random_pair, tiny_backend_model, tiny_config, tiny_model
from tests.helpers.dataset_writers import write_kitti
from tests.helpers.training import FINETUNE, run
from vitas_hf import ViTAStereoModel
from vitas_hf.backends import BACKEND_CLASSES, StereoBackend
from vitas_hf.backends.gmstereo.matching import global_correlation_disparity, local_correlation_disparity
from vitas_hf.backends.igev.cost_volume import all_pairs_row_correlation
from vitas_hf.configuration_vitastereo import BACKENDS
from vitas_hf.conversion import CheckpointConversionError, load_backend_checkpoint


def test_every_backend_is_registered():
    assert set(BACKEND_CLASSES) == set(BACKENDS)
    assert all(issubclass(backend_class, StereoBackend) for backend_class in BACKEND_CLASSES.values())


@pytest.mark.parametrize("backend", BACKENDS)
def test_config_selects_the_backend_and_its_repeated_blocks_exist(backend):
    model = tiny_backend_model(backend)
    assert isinstance(model.backend, BACKEND_CLASSES[backend])
    repeated = set(type(model.backend)._repeated_blocks)
    assert repeated and repeated <= {type(module).__name__ for module in model.backend.modules()}


@pytest.mark.parametrize("backend", BACKENDS)
def test_inference_returns_only_the_final_disparity(backend):
    model = tiny_backend_model(backend)
    left, right = random_pair(batch_size=2)
    with torch.no_grad():
        output = model(left, right)
        single = model(left[1:], right[1:]).predicted_disparity
    assert output.predicted_disparity.shape == (2, 64, 128)
    assert torch.isfinite(output.predicted_disparity).all()
    assert output.initial_disparity is None and output.disparity_predictions is None
    torch.testing.assert_close(output.predicted_disparity[1:], single, rtol=1e-3, atol=2e-3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_training_step_changes_every_backend_parameter(backend):
    model = tiny_backend_model(backend).train()
    before = {name: param.detach().clone() for name, param in model.backend.named_parameters()}
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-2)
    left, right = random_pair()
    output = model(left, right, labels=torch.rand(1, 64, 128) * 30)
    assert output.loss.ndim == 0 and torch.isfinite(output.loss)
    assert torch.equal(output.predicted_disparity, output.disparity_predictions[-1])
    output.loss.backward()
    optimizer.step()
    for name, param in model.backend.named_parameters():
        assert not torch.equal(param, before[name]), name


@pytest.mark.parametrize("num_gru_layers", [1, 2])  # 3: test_a_training_step_changes_every_backend_parameter
def test_every_trainable_parameter_of_igev_gets_a_gradient_at_each_gru_depth(num_gru_layers):
    """DDP fails at its first synchronisation on a parameter that no loss reaches: IGEV builds only the context
    stages, heads and GRUs of its `igev_num_gru_layers` levels (the shipped model has 2)."""
    model = tiny_model(igev_num_gru_layers=num_gru_layers, pafm_drop_path=0.0).train()
    model.freeze_backbone()  # as the training script does: DINOv2's unused mask token is frozen with it
    left, right = random_pair()
    model(left, right, labels=torch.rand(1, 64, 128) * 30, num_iterations=1).loss.backward()
    unused = [name for name, param in model.named_parameters() if param.requires_grad and param.grad is None]
    assert not unused


@pytest.mark.parametrize("backend", BACKENDS)
def test_save_load_round_trip_is_exact(backend, tmp_path):
    model = tiny_backend_model(backend)
    model.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["backend"] == backend
    reloaded = ViTAStereoModel.from_pretrained(tmp_path).eval()
    assert isinstance(reloaded.backend, BACKEND_CLASSES[backend])
    left, right = random_pair()
    with torch.no_grad():
        assert torch.equal(model(left, right).predicted_disparity, reloaded(left, right).predicted_disparity)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bfloat16_weights_give_float32_disparities(backend, native_bfloat16):
    model = tiny_backend_model(backend).to(torch.bfloat16)
    left, right = random_pair()
    with torch.no_grad():
        disparity = model(left, right).predicted_disparity
    assert disparity.dtype == torch.float32 and torch.isfinite(disparity).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_labels_without_a_valid_pixel_give_a_nan_loss(backend):
    model = tiny_backend_model(backend)
    left, right = random_pair()
    with torch.no_grad():
        assert torch.isnan(model(left, right, labels=torch.zeros(1, 64, 128)).loss)


@pytest.mark.parametrize(
    ("backend", "sizes", "foreign_keys"),
    [
        ("gmstereo", {"gmstereo_feature_channels": 128}, ["backbone.conv1.weight", "transformer.layers.0.w"]),
        ("crestereo", {}, ["fnet.conv1.weight", "self_att_fn.layers.0.q_proj.weight"]),
    ],
)
def test_public_head_checkpoints_load_into_the_backend(backend, sizes, foreign_keys, tmp_path):
    """A checkpoint in GMStereo's / CREStereo's layout: the head maps by name, the feature network is left out."""
    donor = tiny_model(seed=1, backend=backend, **sizes)
    head = {k: v for k, v in donor.backend.state_dict().items() if not k.startswith("feature_projections.")}
    checkpoint = {**head, **{key: torch.ones(2) for key in foreign_keys}}
    torch.save({"model": checkpoint, "step": 3}, tmp_path / "public.pth")

    model = tiny_model(seed=2, backend=backend, **sizes)
    projections = {k: v.clone() for k, v in model.backend.state_dict().items() if k.startswith("feature_projections.")}
    left_out, kept = load_backend_checkpoint(model, tmp_path / "public.pth")
    assert left_out == sorted(foreign_keys)
    assert kept == sorted(projections)
    state = model.backend.state_dict()
    assert all(torch.equal(state[key], tensor) for key, tensor in head.items())
    assert all(torch.equal(state[key], tensor) for key, tensor in projections.items())


def test_a_head_checkpoint_of_other_sizes_is_refused(tmp_path):
    donor = tiny_model(backend="gmstereo", gmstereo_feature_channels=128)
    torch.save(donor.backend.state_dict(), tmp_path / "public.pth")
    with pytest.raises(CheckpointConversionError, match=r"feature_flow_attn\.q_proj\.weight \(128, 128\) vs"):
        load_backend_checkpoint(tiny_model(backend="gmstereo", gmstereo_feature_channels=32), tmp_path / "public.pth")
    with pytest.raises(CheckpointConversionError, match="no public head checkpoint layout"):
        load_backend_checkpoint(tiny_model(), tmp_path / "public.pth")


@pytest.mark.slow  # starts Accelerate subprocesses
@pytest.mark.parametrize(
    ("backend", "sizes"),
    [*((backend, {}) for backend in BACKENDS if backend != "igev"), ("igev", {"igev_num_gru_layers": 2})],
    ids=[*(backend for backend in BACKENDS if backend != "igev"), "igev-2-gru-levels"],
)  # IGEV's 3 levels: test_finetune_script; 2 are the shipped model's
def test_two_processes_fine_tune_the_backend(backend, sizes, tmp_path):
    """`examples/finetune_kitti.py` with a config naming the back end, on 2 CPU processes, 2 steps and an evaluation:
    DDP fails at its first synchronisation if a parameter gets no gradient."""
    write_kitti(tmp_path / "kitti", num_frames=6, density=1.0)
    tiny_config(backend=backend, pafm_drop_path=0.0, **BACKEND_SIZES.get(backend, {}), **sizes).save_pretrained(
        tmp_path / "config"
    )
    output_dir = tmp_path / "run"
    run(
        FINETUNE,
        *("--config_name", str(tmp_path / "config"), "--dataset", "kitti2015", "--data_root", str(tmp_path / "kitti")),
        *("--output_dir", str(output_dir), "--max_steps", "2", "--per_device_train_batch_size", "1"),
        *("--crop_size", "64", "128", "--checkpointing_steps", "2", "--eval_steps", "2", "--report_to", "none"),
        num_processes=2,
    )
    log = [json.loads(line) for line in (output_dir / "train_log.jsonl").read_text().splitlines()]
    losses = [entry["loss"] for entry in log if "loss" in entry]
    assert len(losses) == 2 and all(math.isfinite(loss) for loss in losses)
    assert math.isfinite(next(entry for entry in log if "eval" in entry)["eval"]["epe_all"])
    assert json.loads((output_dir / "final" / "config.json").read_text())["backend"] == backend


def test_float16_autocast_keeps_matching_scores_in_float32():
    """float16's range: GMStereo's masked scores (-1e9) and IGEV's unscaled row correlation (a sum over channels of
    products, here 64 x 40 x 40 = 102400 > 65504) are computed in float32."""
    left, right = torch.full((2, 1, 64, 3, 8), 40.0).unbind(0)
    with torch.autocast("cpu", dtype=torch.float16):
        correlation = all_pairs_row_correlation(left, right)
        global_disparity = global_correlation_disparity(left, right)
        local_disparity = local_correlation_disparity(left, right, radius=2)
    assert correlation.dtype == torch.float32 and torch.isfinite(correlation).all()
    assert correlation.max() == 64 * 40 * 40
    assert torch.isfinite(global_disparity).all() and torch.isfinite(local_disparity).all()
