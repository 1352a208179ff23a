"""The paper's text prompt: frame-number, trajectory and points sentences, the points, the question.

Beyond the paper, opt-in: one line per object instance, in the points' format and normalisation, and the
points in metres where known poses gave them.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import torch

__all__ = ["trajectory_scale", "normalized_points", "format_points", "object_entries", "object_numbers",
           "format_objects", "build_prompt", "analysis_prompt",
           "OBJECT_SENTENCES"]

# the preset "prompt" keys of the objects' and metric sentences, with the wording used where a preset has none
OBJECT_SENTENCES = {
    "objects": "Objects seen in the video, at their positions in the same coordinates as the points:",
    "object_format": "{label} {number}: ({x:.2f}, {y:.2f}, {z:.2f})",
    "points_metric": "Points represent the camera's positions in metres.",
}


def trajectory_scale(positions: torch.Tensor, units: str = "relative") -> float:
    """The factor of the prompt's coordinates: 1 / the largest |coordinate| of the path, 1 in metres.

    Args:
        positions: (M, 3) camera centres relative to the first sampled camera.
        units: ``"relative"`` (odometry) or ``"metres"`` (known poses: coordinates stay metres).

    Returns:
        0 when a relative path never moved.
    """
    if units == "metres":
        return 1.0
    extent = float(positions.abs().max()) if positions.numel() else 0.0
    return 1.0 / extent if extent > 1e-9 else 0.0


def normalized_points(positions: torch.Tensor, keyframes: torch.Tensor, units: str = "relative") -> torch.Tensor:
    """Keyframe positions times :func:`trajectory_scale`: the largest |coordinate| of the whole trajectory is 1.

    Args:
        positions: (M, 3) camera centres relative to the first sampled camera.
        keyframes: (K,) long positions into the M frames.
        units: as for :func:`trajectory_scale`.

    Returns:
        (K, 3) float32; all zeros when the camera never moved.
    """
    return (positions[keyframes].double() * trajectory_scale(positions, units)).float()


def format_points(points: torch.Tensor, frame_numbers: Sequence[int], preset: dict[str, Any]) -> str:
    """One entry per keyframe, by default ``Frame 120: (0.12, -0.03, 0.85)``; x right, y down, z forward."""
    spec = preset["prompt"]
    entries = [
        spec["point_format"].format(frame=int(f), x=float(p[0]), y=float(p[1]), z=float(p[2]))
        for f, p in zip(frame_numbers, points)
    ]
    return spec["point_separator"].join(entries)


def object_entries(objects: Optional[Sequence[Any]], positions: torch.Tensor, units: str) -> Optional[list]:
    """``(label, (3,) position)`` of each instance in the prompt's coordinates (:func:`trajectory_scale`); None
    when objects were not asked for."""
    if objects is None:
        return None
    scale = trajectory_scale(positions, units)
    return [(o.label, (o.position.double() * scale).float()) for o in objects]


def object_numbers(labels: Sequence[str]) -> list[int]:
    """Each instance's number within its class, in order (``cat``, ``cat``, ``cup`` -> 1, 2, 1), as the prompt and
    the plots name them."""
    seen: dict[str, int] = {}
    numbers = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        numbers.append(seen[label])
    return numbers


def format_objects(objects: Sequence[tuple[str, torch.Tensor]], preset: dict[str, Any]) -> list[str]:
    """One line per ``(label, (3,) position)``, numbered per class in order: ``cat 1: (0.40, 0.05, 1.20)``."""
    spec = {**OBJECT_SENTENCES, **preset["prompt"]}
    labels = [label for label, _ in objects]
    return [spec["object_format"].format(label=label, number=number, x=float(p[0]), y=float(p[1]), z=float(p[2]))
            for (label, p), number in zip(objects, object_numbers(labels))]


def build_prompt(points: torch.Tensor, frame_numbers: Sequence[int], question: Optional[str], preset: dict[str, Any],
                 objects: Optional[Sequence[tuple[str, torch.Tensor]]] = None, units: str = "relative") -> str:
    """``universal + trajectory + points sentence + points + "\\n" + question`` (the paper's listing).

    Args:
        points, frame_numbers: the keyframes' positions (as :func:`normalized_points` gives them) and numbers.
        question: appended after a newline, if any.
        preset: its ``prompt`` sentences (and, for objects and metres, those of :data:`OBJECT_SENTENCES`).
        objects: ``(label, (3,) position)`` per instance, in the points' coordinates; each gets a line
            after the points, under the preset's ``objects`` sentence. None: the paper's prompt.
        units: ``"metres"`` says so in place of the relative points sentence.
    """
    spec = {**OBJECT_SENTENCES, **preset["prompt"]}
    points_sentence = spec["points_metric"] if units == "metres" else spec["points"]
    sentences = " ".join([spec["universal"], spec["trajectory"], points_sentence])
    text = f"{sentences} {format_points(points, frame_numbers, preset)}"
    if objects:
        text = "\n".join([text, spec["objects"], *format_objects(objects, preset)])
    return f"{text}\n{question}" if question else text


def analysis_prompt(analysis: Any, points: torch.Tensor, frame_numbers: Sequence[int], question: Optional[str],
                    preset: dict[str, Any]) -> str:
    """:func:`build_prompt` for keyframes of a ``VideoAnalysis``: with its objects (if it has them) and units."""
    objects = object_entries(analysis.objects, analysis.positions, analysis.units)
    return build_prompt(points, frame_numbers, question, preset, objects, analysis.units)
