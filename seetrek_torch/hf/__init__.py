"""transformers delivery: See&Trek results as a model family's chat messages and inputs, through its own processor.

Also the messages of OpenAI-compatible chat servers (:func:`openai_messages`), for served models.
"""

from .processor import CONFIG_FILE, PRESET_FILE, SeeTrekBatch, SeeTrekProcessor, answer_labels
from .families import preset_for_model_type, preset_for_processor
from .messages import build_messages, openai_messages

__all__ = ["SeeTrekProcessor", "SeeTrekBatch", "build_messages", "openai_messages", "preset_for_processor",
           "preset_for_model_type", "answer_labels", "PRESET_FILE", "CONFIG_FILE"]
