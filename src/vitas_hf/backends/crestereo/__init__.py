"""The CREStereo back end."""

from .crestereo import CREStereoBackend

__all__ = ["CREStereoBackend"]
