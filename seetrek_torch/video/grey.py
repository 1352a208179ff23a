"""Grey frames for odometry: the luma of RGB frames, downscaled once to the odometry size."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["odometry_size", "grey_frames"]


def odometry_size(height: int, width: int, max_width: int) -> tuple[int, int]:
    """(h, w) of the odometry frames: the source, downscaled once when wider than ``max_width``."""
    if width <= max_width:
        return height, width
    return max(1, round(height * max_width / width)), max_width


def grey_frames(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 RGB (B, 3, H, W) -> float grey (B, 1, h, w) in [0, 1] (BT.601 luma, antialiased resize).

    Frame by frame: a frame's float planes stay in cache (a fifth faster at 640x480 than a chunk at
    once) and a large source is never held in float whole. The luma is summed in float before
    resizing: resizing the uint8 frames first is faster but its rounding to whole grey levels costs
    keypoint precision (rotation misfits up to 3x larger on a pan).
    """
    return torch.cat([_grey_frame(frame, size) for frame in frames.split(1)])


def _grey_frame(frame: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    red, green, blue = frame.unbind(1)
    grey = red.float().mul_(0.299 / 255.0)
    grey = grey.add_(green.float(), alpha=0.587 / 255.0).add_(blue.float(), alpha=0.114 / 255.0).unsqueeze(1)
    if tuple(grey.shape[-2:]) != tuple(size):
        grey = F.interpolate(grey, size=size, mode="bilinear", antialias=True, align_corners=False)
    return grey
