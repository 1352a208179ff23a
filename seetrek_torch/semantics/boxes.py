"""The detector's boxes over a video's sampled frames, kept flat: what was seen where, frame by frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch

from ..errors import InputError

__all__ = ["Boxes"]


@dataclass
class Boxes:
    """Every box of the detected frames of a video; box ``i`` lies on sampled frame ``frame[i]``.

    Attributes:
        frame: (D,) long position of each box's frame among the M sampled frames.
        xyxy: (D, 4) float32 ``x1, y1, x2, y2`` in shown-frame pixels (the frames as players show them).
        score: (D,) float32 detector confidence.
        label: D COCO class names.
    """

    frame: torch.Tensor
    xyxy: torch.Tensor
    score: torch.Tensor
    label: list

    def __post_init__(self) -> None:
        d = int(self.frame.shape[0]) if self.frame.ndim == 1 else -1
        if (d < 0 or self.frame.dtype != torch.long or self.xyxy.dtype != torch.float32
                or tuple(self.xyxy.shape) != (d, 4) or self.score.dtype != torch.float32
                or tuple(self.score.shape) != (d,) or len(self.label) != d):
            raise InputError(f"Boxes: frame (D,) long, xyxy (D, 4) float32, score (D,) float32 and D labels "
                             f"must agree, got {tuple(self.frame.shape)}, {tuple(self.xyxy.shape)}, "
                             f"{tuple(self.score.shape)} and {len(self.label)} labels")

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @classmethod
    def empty(cls) -> "Boxes":
        return cls(torch.zeros(0, dtype=torch.long), torch.zeros(0, 4), torch.zeros(0), [])

    @classmethod
    def of_frames(cls, frames: Sequence[tuple[int, torch.Tensor, torch.Tensor, list]]) -> "Boxes":
        """From ``(position, xyxy (n, 4), score (n,), n labels)`` of each detected frame."""
        frames = [f for f in frames if len(f[3])]
        if not frames:
            return cls.empty()
        position = torch.cat([torch.full((len(labels),), pos, dtype=torch.long) for pos, _, _, labels in frames])
        return cls(position, torch.cat([f[1].float() for f in frames]), torch.cat([f[2].float() for f in frames]),
                   [name for f in frames for name in f[3]])

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe and lossless."""
        return {"frame": self.frame.tolist(), "xyxy": self.xyxy.tolist(), "score": self.score.tolist(),
                "label": list(self.label)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Boxes":
        d = len(data["frame"])
        return cls(torch.tensor(data["frame"], dtype=torch.long).reshape(d),
                   torch.tensor(data["xyxy"], dtype=torch.float32).reshape(d, 4),
                   torch.tensor(data["score"], dtype=torch.float32).reshape(d), list(data["label"]))
