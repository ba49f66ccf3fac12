"""ViTAStereoModel on tiny random-init configs: shapes, save / load, Auto classes, training behaviour, bad input."""

from __future__ import annotations

import re

import pytest
import torch
from transformers import AutoConfig, AutoModel

from tests.helpers import random_pair, tiny_model
from vitas_hf import ViTAStereoConfig, ViTAStereoModel
from vitas_hf.losses import sequence_loss


@pytest.mark.parametrize(("height", "width", "batch_size"), [(64, 128, 1), (128, 64, 2), (128, 192, 1)])
def test_output_shapes_at_several_sizes(model, height, width, batch_size):
    left, right = random_pair(batch_size, height, width)
    with torch.no_grad():
        output = model(left, right, num_iterations=2, output_disparity_predictions=True, output_hidden_states=True)
    assert output.predicted_disparity.shape == (batch_size, height, width)
    assert output.initial_disparity.shape == (batch_size, height, width)
    assert len(output.disparity_predictions) == 2
    assert torch.equal(output.disparity_predictions[-1], output.predicted_disparity)
    assert torch.isfinite(output.predicted_disparity).all()
    assert len(output.backbone_feature_maps) == 4
    assert output.backbone_feature_maps[0].shape == (2 * batch_size, 32, height // 16, width // 16)
    for level, channels in enumerate(model.config.sdm_channels):
        scale = 4 * 2**level
        assert output.feature_pyramid_left[level].shape == (batch_size, channels, height // scale, width // scale)
        assert output.feature_pyramid_right[level].shape == output.feature_pyramid_left[level].shape


def test_inference_returns_only_what_it_computes(model):
    left, right = random_pair()
    with torch.no_grad():
        output = model(left, right)
    assert output.loss is None and output.initial_disparity is None and output.disparity_predictions is None
    assert output.backbone_feature_maps is None
    assert output.predicted_disparity.shape == (1, 64, 128)


def test_batch_items_are_independent(model):
    """A pair's prediction does not depend on the other pairs of its batch (eval mode)."""
    left, right = random_pair(batch_size=2)
    with torch.no_grad():
        batched = model(left, right, num_iterations=2).predicted_disparity
        single = model(left[1:], right[1:], num_iterations=2).predicted_disparity
    torch.testing.assert_close(batched[1:], single, rtol=1e-3, atol=2e-3)  # fp32 reordering noise


def test_save_load_round_trip_is_exact(model, tmp_path):
    model.save_pretrained(tmp_path)
    assert (tmp_path / "model.safetensors").is_file()
    reloaded = ViTAStereoModel.from_pretrained(tmp_path).eval()
    reloaded_state = reloaded.state_dict()
    for key, tensor in model.state_dict().items():
        assert torch.equal(tensor, reloaded_state[key]), key
    left, right = random_pair()
    with torch.no_grad():
        assert torch.equal(
            model(left, right, num_iterations=2).predicted_disparity,
            reloaded(left, right, num_iterations=2).predicted_disparity,
        )


def test_auto_classes(model, tmp_path):
    model.save_pretrained(tmp_path)
    assert isinstance(AutoConfig.from_pretrained(tmp_path), ViTAStereoConfig)
    assert isinstance(AutoModel.from_pretrained(tmp_path), ViTAStereoModel)
    assert isinstance(AutoConfig.for_model("vitastereo"), ViTAStereoConfig)


def test_training_mode_returns_every_iteration_and_loss():
    model = tiny_model().train()
    left, right = random_pair()
    labels = torch.rand(1, 64, 128) * 30
    output = model(left, right, labels=labels)
    assert len(output.disparity_predictions) == model.config.train_iterations
    assert output.loss.ndim == 0 and torch.isfinite(output.loss)
    model.eval()
    assert len(model(left, right, output_disparity_predictions=True).disparity_predictions) == 2  # eval_iterations


def test_backward_reaches_trainable_parameters_only():
    model = tiny_model().train()
    model.freeze_backbone()
    layers = model.backbone.encoder.layer
    trainable_layers = model.config.num_trainable_backbone_layers
    assert all(not p.requires_grad for layer in layers[:-trainable_layers] for p in layer.parameters())
    assert all(p.requires_grad for layer in layers[-trainable_layers:] for p in layer.parameters())
    assert not model.backbone.embeddings.position_embeddings.requires_grad
    assert all(p.requires_grad for p in model.backbone.layernorm.parameters())

    left, right = random_pair()
    model(left, right, labels=torch.rand(1, 64, 128) * 30).loss.backward()
    for name, param in model.named_parameters():
        if param.requires_grad:
            assert param.grad is not None and torch.isfinite(param.grad).all(), name
        else:
            assert param.grad is None, name
    assert any(param.grad.abs().sum() > 0 for param in layers[-1].parameters())


def test_freeze_batch_norm_keeps_running_statistics():
    model = tiny_model().train()
    model.freeze_batch_norm()
    batch_norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert batch_norms and not any(m.training for m in batch_norms)
    before = [m.running_mean.clone() for m in batch_norms]
    left, right = random_pair()
    model(left, right, labels=torch.rand(1, 64, 128) * 30)
    model.train()  # stays frozen across mode switches
    assert not any(m.training for m in batch_norms)
    assert all(torch.equal(b, m.running_mean) for b, m in zip(before, batch_norms, strict=True))


def test_position_embedding_interpolation_rules_differ():
    left, right = random_pair()
    outputs = {}
    for rule in ("original", "transformers"):
        model = tiny_model(position_embedding_interpolation=rule)
        with torch.no_grad():
            outputs[rule] = model(left, right, num_iterations=1, output_hidden_states=True).backbone_feature_maps[0]
    assert not torch.allclose(outputs["original"], outputs["transformers"])


def test_mismatched_views_raise(model):
    left, _ = random_pair(height=64, width=128)
    _, right = random_pair(height=64, width=192)
    with pytest.raises(ValueError, match=r"\(1, 3, 64, 128\).*\(1, 3, 64, 192\)"):
        model(left, right)


def test_unpadded_input_raises(model):
    left, right = random_pair(height=64, width=100)
    with pytest.raises(ValueError, match="multiples of 64.*image processor|ImageProcessor"):
        model(left, right)


@pytest.mark.parametrize("shape", [(3, 64, 128), (1, 1, 64, 128), (1, 4, 64, 128)])
def test_wrong_input_shape_raises(model, shape):
    images = torch.zeros(shape)
    with pytest.raises(ValueError, match="pixel_values_left must have shape"):
        model(images, images)


def test_processor_sizes_are_accepted_and_checked(model):
    left, right = random_pair()
    with torch.no_grad():
        expected = model(left, right, num_iterations=1).predicted_disparity
        sized = model(
            left,
            right,
            num_iterations=1,
            original_sizes=torch.tensor([[60, 100]]),
            resized_sizes=torch.tensor([[30, 50]]),
        )
    assert torch.equal(sized.predicted_disparity, expected)
    with pytest.raises(ValueError, match=r"resized_sizes \[\[65, 128\]\] do not fit the 64x128 inputs"):
        model(left, right, resized_sizes=torch.tensor([[65, 128]]))
    with pytest.raises(ValueError, match=r"original_sizes must have shape \(batch_size, 2\)"):
        model(left, right, original_sizes=torch.tensor([[1, 2], [3, 4]]))


def test_return_dict_false_gives_a_tuple(model):
    left, right = random_pair()
    with torch.no_grad():
        output = model(left, right, num_iterations=1, return_dict=False)
    assert isinstance(output, tuple) and output[0].shape == (1, 64, 128)


def test_wrong_label_shape_raises(model):
    left, right = random_pair()
    with pytest.raises(ValueError, match="labels must have shape"):
        model(left, right, labels=torch.zeros(1, 1, 64, 128))


def test_invalid_iteration_count_raises(model):
    left, right = random_pair()
    with pytest.raises(ValueError, match="num_iterations"):
        model(left, right, num_iterations=0)


def test_loss_ignores_unknown_pixels():
    model = tiny_model(pafm_drop_path=0.0).train()
    model.freeze_batch_norm()
    left, right = random_pair()
    labels = torch.rand(1, 64, 128) * 30 + 1
    labels[:, :, :64] = 0  # unknown
    with_unknown = model(left, right, labels=labels, num_iterations=2).loss
    labels[:, :, :64] = float("nan")
    assert torch.equal(with_unknown, model(left, right, labels=labels, num_iterations=2).loss)


def test_labels_without_a_valid_pixel_give_a_nan_loss_not_0():
    prediction = torch.rand(1, 8, 8, requires_grad=True)
    for labels in (torch.zeros(1, 8, 8), torch.full((1, 8, 8), 300.0)):  # unknown, or all beyond max_disparity
        assert torch.isnan(sequence_loss(prediction, [prediction, prediction], labels, max_disparity=192))


def test_float32_inputs_run_on_bfloat16_weights(native_bfloat16):
    left, right = random_pair()
    with torch.no_grad():
        output = tiny_model().to(torch.bfloat16)(left, right, num_iterations=1)
    assert output.predicted_disparity.dtype == torch.float32 and torch.isfinite(output.predicted_disparity).all()


def test_a_truncated_weights_file_is_named(model, tmp_path):
    model.save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    for model_class in (ViTAStereoModel, AutoModel):
        with pytest.raises(OSError, match=f"{re.escape(str(weights))} cannot be read .*truncated or corrupt"):
            model_class.from_pretrained(tmp_path)


def test_bfloat16_weights_and_autocast_run_with_float32_disparities(native_bfloat16):
    left, right = random_pair()
    with torch.no_grad():
        reference = tiny_model()(left, right, num_iterations=2).predicted_disparity
        with torch.autocast("cpu", dtype=torch.bfloat16):
            autocast = tiny_model()(left, right, num_iterations=2).predicted_disparity
        bf16 = tiny_model().to(torch.bfloat16)(left.bfloat16(), right.bfloat16(), num_iterations=2)
    for disparity in (autocast, bf16.predicted_disparity):
        assert disparity.dtype == torch.float32 and torch.isfinite(disparity).all()
        assert (disparity - reference).abs().mean() < 0.1 * reference.abs().mean()


def test_gradient_checkpointing_of_the_backbone_gives_the_same_gradients():
    model = tiny_model(pafm_drop_path=0.0).train()
    model.freeze_batch_norm()
    left, right = random_pair()
    labels = torch.rand(1, 64, 128) * 30
    model(left, right, labels=labels, num_iterations=2).loss.backward()
    expected = model.backbone.encoder.layer[0].mlp.fc1.weight.grad.clone()
    model.zero_grad()
    model.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    assert all(layer.gradient_checkpointing for layer in model.backbone.encoder.layer)
    model(left, right, labels=labels, num_iterations=2).loss.backward()
    torch.testing.assert_close(model.backbone.encoder.layer[0].mlp.fc1.weight.grad, expected)


def test_cuda_graph_replays_start_a_step_and_clone_their_outputs(monkeypatch):
    """mode="reduce-overhead": a block's outputs must outlive the next replay of its graph (the hooked DINOv2 maps,
    the GRU state), so each call marks a new CUDA-graph step and clones what it returns."""
    monkeypatch.setattr(
        torch.nn.Module, "compile", lambda module, **options: setattr(module, "_compiled_call_impl", module._call_impl)
    )
    steps = []
    monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", lambda: steps.append(1))
    model = tiny_model().compile_repeated_blocks(mode="reduce-overhead")
    layer = model.backbone.encoder.layer[0]
    hidden = torch.randn(1, 5, model.config.backbone_config.hidden_size)
    with torch.no_grad():
        output = layer(hidden)
    assert steps == [1]
    with torch.no_grad():
        plain = layer._call_impl(hidden)
    assert torch.equal(output, plain) and output.data_ptr() != plain.data_ptr()
    left, right = random_pair()
    with torch.no_grad():
        model(left, right, num_iterations=2)
    assert len(steps) == 1 + model.config.backbone_config.num_hidden_layers + 2  # layers, then one per iteration


@pytest.mark.slow  # compiles the repeated blocks with TorchInductor (C++ code generation)
def test_compiled_repeated_blocks_give_the_same_disparity_and_keep_the_weight_names(tmp_path):
    model = tiny_model().eval()
    left, right = random_pair()
    with torch.no_grad():
        expected = model(left, right, num_iterations=2).predicted_disparity
    names = list(model.state_dict())
    model.compile_repeated_blocks(backend="eager")  # dynamo's capture without inductor's code generation (minutes)
    try:
        compiled = [name for name, module in model.named_modules() if module._compiled_call_impl is not None]
        layers = [f"backbone.encoder.layer.{index}" for index in range(model.config.backbone_config.num_hidden_layers)]
        assert compiled == [*layers, "backend.update_block"]
        with torch.no_grad():
            torch.testing.assert_close(model(left, right, num_iterations=2).predicted_disparity, expected)
        assert list(model.state_dict()) == names
        model.save_pretrained(tmp_path)
        assert list(ViTAStereoModel.from_pretrained(tmp_path).state_dict()) == names
    finally:
        torch._dynamo.reset()
