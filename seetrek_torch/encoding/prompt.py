"""The paper's text prompt: frame-number, trajectory and points sentences, the points, the question."""

from __future__ import annotations

from typing import Any, Optional, Sequence

import torch

__all__ = ["normalized_points", "format_points", "build_prompt"]


def normalized_points(positions: torch.Tensor, keyframes: torch.Tensor) -> torch.Tensor:
    """Keyframe positions scaled so the largest |coordinate| of the whole trajectory is 1.

    Args:
        positions: (M, 3) camera centres relative to the first sampled camera.
        keyframes: (K,) long positions into the M frames.

    Returns:
        (K, 3) float32; all zeros when the camera never moved.
    """
    extent = positions.abs().max() if positions.numel() else torch.tensor(0.0)
    scale = 1.0 / float(extent) if float(extent) > 1e-9 else 0.0
    return (positions[keyframes].double() * scale).float()


def format_points(points: torch.Tensor, frame_numbers: Sequence[int], preset: dict[str, Any]) -> str:
    """One entry per keyframe, by default ``Frame 120: (0.12, -0.03, 0.85)``; x right, y down, z forward."""
    spec = preset["prompt"]
    entries = [
        spec["point_format"].format(frame=int(f), x=float(p[0]), y=float(p[1]), z=float(p[2]))
        for f, p in zip(frame_numbers, points)
    ]
    return spec["point_separator"].join(entries)


def build_prompt(points: torch.Tensor, frame_numbers: Sequence[int], question: Optional[str], preset: dict[str, Any]) -> str:
    """``universal + trajectory + points sentence + points + "\\n" + question`` (the paper's listing)."""
    spec = preset["prompt"]
    sentences = " ".join([spec["universal"], spec["trajectory"], spec["points"]])
    text = f"{sentences} {format_points(points, frame_numbers, preset)}"
    return f"{text}\n{question}" if question else text
