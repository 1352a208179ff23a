"""seetrek_torch: See&Trek training-free spatial prompts for multimodal LLMs, on CPU with PyTorch and Kornia."""

from .collate import SeeTrekCollator
from .config import PROFILES, SeeTrekConfig
from .errors import (
    ConfigError,
    DetectorError,
    DetectorMissingError,
    InputError,
    ItemError,
    MissingDependencyError,
    SeeTrekError,
    VideoReadError,
)
from .pipeline.module import SeeTrek, analyze_video
from .pipeline.results import SeeTrekResult, VideoAnalysis

__all__ = [
    "SeeTrek",
    "SeeTrekCollator",
    "SeeTrekConfig",
    "PROFILES",
    "SeeTrekResult",
    "VideoAnalysis",
    "analyze_video",
    "SeeTrekError",
    "InputError",
    "VideoReadError",
    "DetectorError",
    "DetectorMissingError",
    "ConfigError",
    "ItemError",
    "MissingDependencyError",
]

__version__ = "0.1.0"
