"""Cost-volume back ends: each takes the ViTAS [`FeaturePyramid`] and the images and returns disparities."""

from __future__ import annotations

from torch import nn

from ..configuration_vitastereo import ViTAStereoConfig
from .base import FeaturePyramid, StereoBackendOutput
from .igev import IGEVBackend

BACKEND_CLASSES: dict[str, type[nn.Module]] = {"igev": IGEVBackend}


def build_backend(config: ViTAStereoConfig) -> nn.Module:
    """The back end named by `config.backend`."""
    return BACKEND_CLASSES[config.backend](config)


__all__ = ["BACKEND_CLASSES", "FeaturePyramid", "IGEVBackend", "StereoBackendOutput", "build_backend"]
