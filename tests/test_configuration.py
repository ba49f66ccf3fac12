"""ViTAStereoConfig: released defaults, derived sizes, serialisation, and errors on inconsistent sizes."""

from __future__ import annotations

import json

import pytest
from huggingface_hub.errors import StrictDataclassClassValidationError

from tests.helpers import tiny_config
from vitas_hf import ViTAStereoConfig


def test_defaults_are_the_released_model():
    config = ViTAStereoConfig()
    backbone = config.backbone_config
    assert (backbone.hidden_size, backbone.num_hidden_layers, backbone.num_attention_heads) == (1024, 24, 16)
    assert backbone.patch_size == 14 and backbone.image_size == 518
    assert config.hooked_layers == [6, 12, 18, 24]
    assert config.sdm_channels == [48, 64, 192, 160]
    assert config.sdm_hidden_channels == [512, 512, 512]  # half the ViT width
    assert config.cam_num_splits == [8, 4, 2, 2]
    assert (config.train_iterations, config.eval_iterations, config.max_disparity) == (22, 32, 192)
    assert config.padding_multiple == 64 and config.num_trainable_backbone_layers == 5


def test_sdm_hidden_width_follows_the_backbone_unless_set():
    assert tiny_config().sdm_hidden_channels == [16, 16, 16]
    assert tiny_config(sdm_hidden_channels=[8, 12, 16]).sdm_hidden_channels == [8, 12, 16]


def test_round_trip(tmp_path):
    config = tiny_config(cam_num_layers=1, loss_robust_scale=3.0)
    config.save_pretrained(tmp_path)
    reloaded = ViTAStereoConfig.from_pretrained(tmp_path)
    assert reloaded.to_dict() == config.to_dict()
    assert reloaded.backbone_config.out_indices == [1, 2, 3, 4]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"pafm_num_heads": 3}, "pafm_num_heads=3 must divide the fine SDM width 16"),
        ({"backbone": {"out_indices": [1, 2, 3]}}, "out_indices must be 4 increasing stages in 1..4"),
        ({"backbone": {"out_indices": [0, 1, 2, 3]}}, "out_indices must be 4 increasing stages in 1..4"),
        ({"cam_num_splits": [8, 4, 2, 4]}, "cam_num_splits\\[3\\]=4"),
        ({"max_disparity": 48}, "max_disparity=48 must be a multiple of 32"),
        ({"sdm_channels": [16, 16, 32]}, "sdm_channels must hold 4 positive numbers"),
        ({"sdm_channels": [18, 16, 32, 32], "pafm_num_heads": 2}, "multiples of 4"),
        ({"backend": "raftstereo"}, "backend must be one of"),
        ({"position_embedding_interpolation": "nearest"}, "position_embedding_interpolation must be one of"),
        ({"igev_correlation_groups": 5}, "igev_correlation_groups=5 must divide"),
        ({"backbone": {"num_attention_heads": 3}}, "num_attention_heads=3 must divide backbone_config.hidden_size=32"),
        ({"loss_robust_scale": 0.0}, "loss_robust_scale must be a positive number of pixels or None, got 0.0"),
        (
            {"loss_robust_scale": float("inf")},
            "loss_robust_scale must be a positive number of pixels or None, got inf",
        ),
    ],
)
def test_inconsistent_sizes_fail_at_construction(overrides, message):
    """Each inconsistency is named in the error."""
    with pytest.raises(StrictDataclassClassValidationError, match=message):
        tiny_config(**overrides)


def test_a_backbone_config_without_its_model_type_is_named():
    with pytest.raises(ValueError, match=r"backbone_config needs its model_type \('dinov2'\)"):
        ViTAStereoConfig(backbone_config={"num_hidden_layers": 12})


def test_hooked_stages_beyond_the_depth_are_named_before_the_backbone_is_built(tmp_path):
    message = (
        r"backbone_config.out_indices must be 4 increasing stages in 1..4 \(backbone_config.num_hidden_layers\), "
        r"got \[1, 2, 3, 9\]"
    )
    with pytest.raises(ValueError, match=message):
        tiny_config(backbone={"out_indices": [1, 2, 3, 9]})
    tiny_config().save_pretrained(tmp_path)  # the same in an edited config.json
    saved = json.loads((tmp_path / "config.json").read_text())
    saved["backbone_config"]["out_indices"] = [1, 2, 3, 9]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=message):
        ViTAStereoConfig.from_pretrained(tmp_path)
