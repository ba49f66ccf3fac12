"""The ViTAS adapter: Scale Diversity Module (SDM), Preserving Attention Fusion Module (PAFM), Cross-Attention Module
(CAM), and the adapter that chains them."""

from .cam import CrossAttentionModule
from .pafm import PreservingAttentionFusionModule
from .sdm import ScaleDiversityModule
from .vitas import ViTASAdapter

__all__ = ["CrossAttentionModule", "PreservingAttentionFusionModule", "ScaleDiversityModule", "ViTASAdapter"]
