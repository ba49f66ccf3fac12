"""The GMStereo (UniMatch) back end."""

from .gmstereo import GMStereoBackend

__all__ = ["GMStereoBackend"]
