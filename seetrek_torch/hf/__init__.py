"""transformers delivery: See&Trek results as a model family's chat messages and inputs, through its own processor."""

from .processor import (
    CONFIG_FILE,
    PRESET_FILE,
    SeeTrekBatch,
    SeeTrekProcessor,
    answer_labels,
    build_messages,
    preset_for_processor,
)

__all__ = ["SeeTrekProcessor", "SeeTrekBatch", "build_messages", "preset_for_processor", "answer_labels",
           "PRESET_FILE", "CONFIG_FILE"]
