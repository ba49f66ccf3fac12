"""
Back ends: each takes the ViTAS [`FeaturePyramid`] and the images and returns a [`StereoBackendOutput`] from
`forward(pyramid, image_left, image_right, num_iterations, output_all)`, and its own training loss of that output
from `loss(output, labels)`.
"""

from __future__ import annotations

from torch import nn

from ..adapter.pyramid import FeaturePyramid
from ..configuration_vitastereo import ViTAStereoConfig
from .base import StereoBackendOutput
from .crestereo import CREStereoBackend
from .gmstereo import GMStereoBackend
from .igev import IGEVBackend

BACKEND_CLASSES: dict[str, type[nn.Module]] = {
    "igev": IGEVBackend,
    "gmstereo": GMStereoBackend,
    "crestereo": CREStereoBackend,
}


def build_backend(config: ViTAStereoConfig) -> nn.Module:
    """The back end named by `config.backend`."""
    return BACKEND_CLASSES[config.backend](config)


__all__ = [
    "BACKEND_CLASSES",
    "CREStereoBackend",
    "FeaturePyramid",
    "GMStereoBackend",
    "IGEVBackend",
    "StereoBackendOutput",
    "build_backend",
]
