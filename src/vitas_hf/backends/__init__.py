"""
Back ends: each a [`StereoBackend`] (its contract is that class's docstring, in `base.py`) in a folder of its own,
named here in `BACKEND_CLASSES` by the `config.backend` that selects it.
"""

from __future__ import annotations

from ..adapter.pyramid import FeaturePyramid
from ..configuration_vitastereo import ViTAStereoConfig
from .base import StereoBackend, StereoBackendOutput
from .crestereo import CREStereoBackend
from .gmstereo import GMStereoBackend
from .igev import IGEVBackend

BACKEND_CLASSES: dict[str, type[StereoBackend]] = {
    "igev": IGEVBackend,
    "gmstereo": GMStereoBackend,
    "crestereo": CREStereoBackend,
}


def build_backend(config: ViTAStereoConfig) -> StereoBackend:
    """The back end named by `config.backend`."""
    return BACKEND_CLASSES[config.backend](config)


__all__ = [
    "BACKEND_CLASSES",
    "CREStereoBackend",
    "FeaturePyramid",
    "GMStereoBackend",
    "IGEVBackend",
    "StereoBackend",
    "StereoBackendOutput",
    "build_backend",
]
