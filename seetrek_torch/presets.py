"""Per-model-family presets (the top-level ``transforms/`` folder), loaded by name or path."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any, Union

from .errors import ConfigError

__all__ = ["load_preset", "available_presets"]

_PROMPT_KEYS = ("universal", "trajectory", "points", "point_format", "point_separator")
_FRAMES_AS = ("images", "video")


def _shipped():
    return resources.files("seetrek_torch") / "_transforms"


def available_presets() -> list[str]:
    """Names of the presets shipped with the package."""
    return sorted(p.name[: -len(".json")] for p in _shipped().iterdir() if p.name.endswith(".json"))


def _validate(preset: Any, origin: str) -> dict[str, Any]:
    if not isinstance(preset, dict):
        raise ConfigError(f"preset {origin}: top level must be a JSON object")
    prompt = preset.get("prompt")
    if not isinstance(prompt, dict) or any(not isinstance(prompt.get(k), str) for k in _PROMPT_KEYS):
        raise ConfigError(f"preset {origin}: 'prompt' must be an object with string keys {list(_PROMPT_KEYS)}")
    try:
        prompt["point_format"].format(frame=0, x=0.0, y=0.0, z=0.0)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"preset {origin}: point_format may use only {{frame}}, {{x}}, {{y}}, {{z}}: {exc}") from exc
    if preset.get("frames_as", "images") not in _FRAMES_AS:
        raise ConfigError(f"preset {origin}: frames_as must be one of {_FRAMES_AS}")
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
