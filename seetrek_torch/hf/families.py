"""Which shipped preset a transformers processor or checkpoint gets: by its model type, else by its processor class.

The model type (``config.model_type``) names the family exactly. Processor classes are shared across
families (``Qwen3VLProcessor`` serves several Qwen generations, ``Exaone4_5_Processor`` both EXAONE 4.5 and
LLaVA-OneVision-1.5), so a class names a family only where a preset claims it; each preset lists both.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Optional

from ..encoding.presets import available_presets, load_preset

__all__ = ["preset_for_processor", "preset_for_model_type"]


@lru_cache(maxsize=1)
def _claims() -> tuple[dict[str, str], dict[str, str]]:
    """model type -> preset and processor class name -> preset, over the shipped presets."""
    by_model_type, by_class = {}, {}
    for name in available_presets():
        preset = load_preset(name)
        by_model_type.update({model_type: name for model_type in preset.get("model_types", [])})
        by_class.update({cls: name for cls in preset.get("processor_classes", [])})
    return by_model_type, by_class


def preset_for_model_type(model_type: Optional[str]) -> Optional[str]:
    """The shipped preset of a checkpoint's ``config.model_type``; None for a model type no preset lists."""
    return _claims()[0].get(model_type) if model_type else None


def preset_for_processor(processor: Any, model_type: Optional[str] = None) -> str:
    """The shipped preset of a processor's model family; ``"default"`` for any other processor.

    Args:
        processor: a transformers processor.
        model_type: the checkpoint's ``config.model_type`` when known (``model.config.model_type``); it
            decides over the processor's class, which several families share.
    """
    by_type = preset_for_model_type(model_type)
    if by_type is not None:
        return by_type
    by_class = _claims()[1]
    for cls in type(processor).__mro__:
        if cls.__name__ in by_class:
            return by_class[cls.__name__]
    return "default"
