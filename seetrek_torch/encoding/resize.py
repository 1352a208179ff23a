"""Downscaling keyframes to a preset's ``frame_size`` before the markers are drawn."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..errors import InputError

__all__ = ["fit_long_side"]


def fit_long_side(frames: torch.Tensor, long_side: Optional[int]) -> torch.Tensor:
    """Downscale frames whose long side exceeds ``long_side``, keeping the aspect ratio (never upscales).

    Args:
        frames: (B, 3, H, W) uint8 RGB.
        long_side: the largest allowed side in pixels, or None to keep the frames as they are.

    Returns:
        (B, 3, h, w) uint8 with ``max(h, w) <= long_side``; ``frames`` itself when nothing changes.
    """
    if frames.ndim != 4 or frames.shape[1] != 3 or frames.dtype != torch.uint8:
        raise InputError(f"frames must be uint8 (B, 3, H, W), got {frames.dtype} {tuple(frames.shape)}")
    height, width = frames.shape[-2:]
    if long_side is None or max(height, width) <= long_side:
        return frames
    scale = long_side / max(height, width)
    size = (max(1, round(height * scale)), max(1, round(width * scale)))
    # antialiased area-like filtering keeps thin structures (and later the marker digits) from aliasing
    resized = F.interpolate(frames.float(), size=size, mode="bilinear", antialias=True, align_corners=False)
    return resized.round_().clamp_(0, 255).to(torch.uint8)
