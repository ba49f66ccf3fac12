"""vitas-hf: ViTAStereo in Hugging Face transformers conventions."""

from transformers import AutoConfig, AutoImageProcessor, AutoModel
from transformers.pipelines import PIPELINE_REGISTRY

from .configuration_vitastereo import ViTAStereoConfig
from .disparity import disparity_to_depth
from .image_processing_vitastereo import ViTAStereoImageProcessor
from .metrics import StereoMetrics
from .modeling_vitastereo import ViTAStereoModel, ViTAStereoOutput, ViTAStereoPreTrainedModel
from .pipeline_stereo_matching import StereoMatchingPipeline
from .visualization import colorize_disparity
from .warm_start import VideoWarmStart

AutoConfig.register(ViTAStereoConfig.model_type, ViTAStereoConfig, exist_ok=True)
AutoModel.register(ViTAStereoConfig, ViTAStereoModel, exist_ok=True)
# The processor is plain torch: it serves both of transformers' backend names, with or without torchvision.
AutoImageProcessor.register(
    ViTAStereoConfig,
    image_processor_classes={"torchvision": ViTAStereoImageProcessor, "pil": ViTAStereoImageProcessor},
    exist_ok=True,
)
PIPELINE_REGISTRY.register_pipeline(
    "stereo-matching", pipeline_class=StereoMatchingPipeline, pt_model=AutoModel, type="image"
)

__all__ = [
    "ViTAStereoConfig",
    "ViTAStereoImageProcessor",
    "ViTAStereoModel",
    "ViTAStereoOutput",
    "ViTAStereoPreTrainedModel",
    "StereoMatchingPipeline",
    "StereoMetrics",
    "VideoWarmStart",
    "colorize_disparity",
    "disparity_to_depth",
]
