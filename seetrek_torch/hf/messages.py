"""Chat messages of a See&Trek result: a processor's (tensors) and an OpenAI-compatible server's (data-URL PNGs).

Both keep the presets' order: the keyframes, the BEV image, the 3D image, then the spatial prompt.
"""

from __future__ import annotations

import base64
from typing import Any, Optional, Union

from ..encoding.png import encode_png
from ..encoding.presets import load_preset
from ..encoding.prompt import analysis_prompt
from ..pipeline.results import SeeTrekResult

__all__ = ["build_messages", "openai_messages", "prompt_text"]


def prompt_text(result: Any, preset: dict, question: Optional[str]) -> str:
    """``result.prompt``, or the prompt rebuilt around ``question`` with the preset's sentences."""
    if question is None:
        return result.prompt
    if isinstance(result, SeeTrekResult):
        return analysis_prompt(result.analysis, result.points, result.keyframe_indices.tolist(), question, preset)
    return question  # a plain-frames fallback has no spatial sentences to keep


def build_messages(result: Any, preset: dict, question: Optional[str] = None) -> list[dict]:
    """One user turn: the keyframes, the BEV and 3D images, then the spatial prompt.

    The keyframes are K ``{"type": "image", "image": (3, H, W) uint8}`` blocks, or one
    ``{"type": "video", "video": (K * r, 3, H, W) uint8}`` block when ``preset["frames_as"] == "video"``, each
    keyframe ``r = preset["frames_per_keyframe"]`` times (default 1: the result's own tensor, unchanged).

    Args:
        result: a SeeTrekResult, or a ``UniformFrames`` fallback (keyframes only).
        preset: a loaded preset (see :func:`~seetrek_torch.encoding.presets.load_preset`).
        question: None keeps ``result.prompt``; a question rebuilds the prompt with it.
    """
    frames = result.keyframes
    if preset.get("frames_as", "images") == "video":
        repeat = preset.get("frames_per_keyframe", 1)
        content = [{"type": "video", "video": frames if repeat == 1 else frames.repeat_interleave(repeat, dim=0)}]
    else:
        content = [{"type": "image", "image": frame} for frame in frames.unbind(0)]
    content += [{"type": "image", "image": image} for image in result.images()[frames.shape[0]:]]
    content.append({"type": "text", "text": prompt_text(result, preset, question)})
    return [{"role": "user", "content": content}]


def openai_messages(result: Any, question: Optional[str] = None, preset: Union[str, dict] = "default") -> list[dict]:
    """One user turn for an OpenAI-compatible chat API (vLLM, SGLang, ``transformers serve``).

    The K marked keyframes and the two plots as ``image_url`` parts holding ``data:image/png;base64`` URLs,
    then the prompt as a ``text`` part. PNG keeps the frame numbers and markers exact.

    Args:
        result: a SeeTrekResult, or a ``UniformFrames`` fallback (keyframes only).
        question: None keeps ``result.prompt``; a question rebuilds the prompt with it.
        preset: the preset (name, path or loaded) whose sentences a rebuilt prompt uses.

    Returns:
        ``[{"role": "user", "content": [...]}]``, for ``client.chat.completions.create(messages=...)``.
    """
    preset = preset if isinstance(preset, dict) else load_preset(preset)
    content = [{"type": "image_url", "image_url": {"url": _data_url(image)}} for image in result.images()]
    content.append({"type": "text", "text": prompt_text(result, preset, question)})
    return [{"role": "user", "content": content}]


def _data_url(image: Any) -> str:
    return "data:image/png;base64," + base64.b64encode(encode_png(image)).decode("ascii")
