"""The IGEV-Stereo back end."""

from .igev import IGEVBackend

__all__ = ["IGEVBackend"]
