"""Per-model-family presets (the top-level ``transforms/`` folder), loaded by name or path.

A preset is a JSON object:

- ``prompt`` (required): the sentences of the paper's listing and the point format; beyond the paper,
  ``objects``, ``object_format`` and ``points_metric`` (for ``objects=True`` and known poses; defaults in
  :data:`seetrek_torch.encoding.prompt.OBJECT_SENTENCES`).
- ``frames_as``: ``"images"`` (K image blocks) or ``"video"`` (one video block of K frames).
- ``frames_per_keyframe``: with ``"video"``, how many times each keyframe is repeated in the video block
  (default 1). A family whose video patches merge consecutive frames (Qwen3-VL: 2) gets each keyframe as
  a temporal patch of its own, with its own timestamp, at the token cost of K images.
- ``frame_size``: long side in pixels that larger keyframes are downscaled to before the markers are
  drawn, or ``null`` to keep the source resolution.
- ``plot_size``: ``[height, width]`` of the BEV and 3D images, or ``null`` for the keyframes' size.
- ``marker``: ``{"radius_fraction": r}``, the marker disc's radius as a fraction of the keyframe's
  shorter side (default 0.07).
- ``selection``: defaults for :func:`config_from_preset`: ``interval``, ``keyframes``, ``method``.
- ``processor_kwargs``: keyword arguments for the transformers processor call (see ``seetrek_torch.hf``).
- ``model_types``, ``processor_classes``: the checkpoints' ``config.model_type`` values and the processor
  class names that get this preset (:func:`seetrek_torch.hf.preset_for_processor`).
- ``name``, ``description``: free text.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any, Union

from ..config import SeeTrekConfig
from ..errors import ConfigError

__all__ = ["load_preset", "available_presets", "config_from_preset"]

_PROMPT_KEYS = ("universal", "trajectory", "points", "point_format", "point_separator")
_OBJECT_PROMPT_KEYS = ("objects", "object_format", "points_metric")  # optional
_FRAMES_AS = ("images", "video")
_KEYS = (
    "name", "description", "prompt", "frames_as", "frames_per_keyframe", "frame_size", "plot_size", "selection",
    "processor_kwargs", "marker", "model_types", "processor_classes",
)
# preset selection key -> SeeTrekConfig field
_SELECTION = {"interval": "interval", "keyframes": "keyframes", "method": "selection"}


def _shipped():
    return resources.files("seetrek_torch") / "_transforms"


def available_presets() -> list[str]:
    """Names of the presets shipped with the package."""
    return sorted(p.name[: -len(".json")] for p in _shipped().iterdir() if p.name.endswith(".json"))


def _is_size(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 16


def _validate(preset: Any, origin: str) -> dict[str, Any]:
    if not isinstance(preset, dict):
        raise ConfigError(f"preset {origin}: top level must be a JSON object")
    unknown = sorted(set(preset) - set(_KEYS))
    if unknown:
        raise ConfigError(f"preset {origin}: unknown key(s) {unknown}; known: {list(_KEYS)}")
    prompt = preset.get("prompt")
    if not isinstance(prompt, dict) or any(not isinstance(prompt.get(k), str) for k in _PROMPT_KEYS):
        raise ConfigError(f"preset {origin}: 'prompt' must be an object with string keys {list(_PROMPT_KEYS)}")
    try:
        prompt["point_format"].format(frame=0, x=0.0, y=0.0, z=0.0)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"preset {origin}: point_format may use only {{frame}}, {{x}}, {{y}}, {{z}}: {exc}") from exc
    if any(not isinstance(prompt.get(k, ""), str) for k in _OBJECT_PROMPT_KEYS):
        raise ConfigError(f"preset {origin}: prompt keys {list(_OBJECT_PROMPT_KEYS)} must be strings")
    try:
        prompt.get("object_format", "").format(label="cat", number=1, x=0.0, y=0.0, z=0.0)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"preset {origin}: object_format may use only {{label}}, {{number}}, {{x}}, {{y}}, {{z}}: "
                          f"{exc}") from exc
    if preset.get("frames_as", "images") not in _FRAMES_AS:
        raise ConfigError(f"preset {origin}: frames_as must be one of {_FRAMES_AS}")
    repeat = preset.get("frames_per_keyframe", 1)
    if not (isinstance(repeat, int) and not isinstance(repeat, bool) and 1 <= repeat <= 4):
        raise ConfigError(f"preset {origin}: frames_per_keyframe must be an int from 1 to 4, got {repeat!r}")
    for key in ("model_types", "processor_classes"):
        names = preset.get(key, [])
        if not (isinstance(names, list) and all(isinstance(name, str) and name for name in names)):
            raise ConfigError(f"preset {origin}: {key} must be a list of names, got {names!r}")
    frame_size = preset.get("frame_size")
    if frame_size is not None and not _is_size(frame_size):
        raise ConfigError(f"preset {origin}: frame_size must be null or an int >= 16, got {frame_size!r}")
    plot_size = preset.get("plot_size")
    if plot_size is not None and not (isinstance(plot_size, list) and len(plot_size) == 2
                                      and all(_is_size(s) for s in plot_size)):
        raise ConfigError(f"preset {origin}: plot_size must be null or [height, width] of ints >= 16, got {plot_size!r}")
    marker = preset.get("marker", {})
    radius = marker.get("radius_fraction", 0.07) if isinstance(marker, dict) else None
    if set(marker) - {"radius_fraction"} or not isinstance(radius, (int, float)) or not 0.02 <= radius <= 0.3:
        raise ConfigError(f"preset {origin}: marker must be {{\"radius_fraction\": 0.02..0.3}}, got {marker!r}")
    selection = preset.get("selection", {})
    if not isinstance(selection, dict) or set(selection) - set(_SELECTION):
        raise ConfigError(f"preset {origin}: selection must be an object with keys among {list(_SELECTION)}")
    try:
        SeeTrekConfig(**{_SELECTION[k]: v for k, v in selection.items()})
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"preset {origin}: invalid selection {selection}: {exc}") from exc
    if not isinstance(preset.get("processor_kwargs", {}), dict):
        raise ConfigError(f"preset {origin}: processor_kwargs must be a JSON object")
    return preset


def load_preset(name_or_path: Union[str, Path]) -> dict[str, Any]:
    """Load and validate a preset: a shipped name (see :func:`available_presets`) or a JSON file path."""
    text_path = str(name_or_path)
    if text_path.endswith(".json") or Path(text_path).is_file():
        path = Path(text_path)
        if not path.is_file():
            raise ConfigError(f"preset file {text_path!r} does not exist")
        text, origin = path.read_text(encoding="utf-8"), text_path
    else:
        entry = _shipped() / f"{text_path}.json"
        if not entry.is_file():
            raise ConfigError(f"unknown preset {text_path!r}; shipped presets: {available_presets()}")
        text, origin = entry.read_text(encoding="utf-8"), text_path
    try:
        preset = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"preset {origin}: invalid JSON: {exc}") from exc
    return _validate(preset, origin)


def config_from_preset(name_or_path: Union[str, Path], **overrides: Any) -> SeeTrekConfig:
    """A SeeTrekConfig using the preset, with its ``selection`` defaults, then ``overrides`` applied."""
    selection = load_preset(name_or_path).get("selection", {})
    defaults = {_SELECTION[k]: v for k, v in selection.items()}
    return SeeTrekConfig(preset=str(name_or_path)).replace(**{**defaults, **overrides})
