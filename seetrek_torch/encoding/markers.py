"""Spatiotemporal encoding: a colour-coded disc with the frame number, drawn on keyframe tensors."""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import torch
import torch.nn.functional as F

from ..errors import InputError

__all__ = ["draw_markers", "text_mask", "marker_geometry"]

# 5x7 bitmaps of the ten digits, one string per row ("#" = ink)
_DIGITS = {
    "0": (" ### ", "#   #", "#  ##", "# # #", "##  #", "#   #", " ### "),
    "1": ("  #  ", " ##  ", "  #  ", "  #  ", "  #  ", "  #  ", " ### "),
    "2": (" ### ", "#   #", "    #", "   # ", "  #  ", " #   ", "#####"),
    "3": ("#####", "   # ", "  #  ", "   # ", "    #", "#   #", " ### "),
    "4": ("   # ", "  ## ", " # # ", "#  # ", "#####", "   # ", "   # "),
    "5": ("#####", "#    ", "#### ", "    #", "    #", "#   #", " ### "),
    "6": ("  ## ", " #   ", "#    ", "#### ", "#   #", "#   #", " ### "),
    "7": ("#####", "    #", "   # ", "  #  ", " #   ", " #   ", " #   "),
    "8": (" ### ", "#   #", "#   #", " ### ", "#   #", "#   #", " ### "),
    "9": (" ### ", "#   #", "#   #", " ####", "    #", "   # ", " ##  "),
}
_GLYPH_H, _GLYPH_W, _GAP = 7, 5, 1


@lru_cache(maxsize=None)
def _glyph(char: str) -> torch.Tensor:
    return torch.tensor([[c == "#" for c in row] for row in _DIGITS[char]])


def text_mask(text: str, scale: int) -> torch.Tensor:
    """Bitmap of a string of digits, each font pixel ``scale`` x ``scale``: (7*scale, W) bool."""
    if not text or not text.isdigit():
        raise InputError(f"marker labels must be non-negative integers, got {text!r}")
    gap = torch.zeros(_GLYPH_H, _GAP, dtype=torch.bool)
    parts = [p for c in text for p in (_glyph(c), gap)][:-1]
    bitmap = torch.cat(parts, dim=1)
    return bitmap.repeat_interleave(scale, 0).repeat_interleave(scale, 1)


def marker_geometry(height: int, width: int, radius_fraction: float = 0.07) -> tuple[int, int, int]:
    """Centre (x, y) and radius of the marker disc: top-right, radius a fraction of the shorter side."""
    radius = max(10, round(radius_fraction * min(height, width)))
    margin = radius + max(4, radius // 3)
    return width - margin, margin, radius


def _text_scale(text: str, radius: int) -> int:
    """Largest font scale whose text box fits in the disc (at least 1)."""
    text_w = len(text) * (_GLYPH_W + _GAP) - _GAP
    scale = 1
    while ((scale + 1) * text_w) ** 2 + ((scale + 1) * _GLYPH_H) ** 2 <= (1.8 * radius) ** 2:
        scale += 1
    return scale


def draw_markers(
    frames: torch.Tensor, labels: Sequence[int], colors: torch.Tensor, radius_fraction: float = 0.07
) -> torch.Tensor:
    """Draw a filled disc in ``colors`` with ``labels`` in white (outlined in black) on each frame.

    Args:
        frames: (K, 3, H, W) uint8 RGB.
        labels: K non-negative integers (source frame numbers).
        colors: (K, 3) RGB floats in [0, 1] or uint8.
        radius_fraction: disc radius as a fraction of the shorter side.

    Returns:
        (K, 3, H, W) uint8, a new tensor.
    """
    if frames.ndim != 4 or frames.shape[1] != 3 or frames.dtype != torch.uint8:
        raise InputError(f"frames must be uint8 (K, 3, H, W), got {frames.dtype} {tuple(frames.shape)}")
    k, _, h, w = frames.shape
    if len(labels) != k or colors.shape != (k, 3):
        raise InputError(f"need {k} labels and (K, 3) colours, got {len(labels)} and {tuple(colors.shape)}")
    rgb = colors if colors.dtype == torch.uint8 else (colors.double().clamp(0, 1) * 255).round().to(torch.uint8)
    cx, cy, radius = marker_geometry(h, w, radius_fraction)
    # all work happens on the marker's bounding box; the rest of the frame is copied as is
    y0, y1, x0, x1 = max(cy - radius, 0), min(cy + radius + 1, h), max(cx - radius, 0), min(cx + radius + 1, w)
    yy, xx = torch.meshgrid(torch.arange(y0, y1), torch.arange(x0, x1), indexing="ij")
    disc = ((xx - cx) ** 2 + (yy - cy) ** 2 <= radius**2)[None]
    ink = torch.zeros(k, y1 - y0, x1 - x0, dtype=torch.bool)
    for i, label in enumerate(labels):
        text = str(int(label))
        mask = text_mask(text, _text_scale(text, radius))
        th, tw = mask.shape
        top, left = cy - th // 2, cx - tw // 2
        ty0, tx0, ty1, tx1 = max(top, y0), max(left, x0), min(top + th, y1), min(left + tw, x1)
        ink[i, ty0 - y0 : ty1 - y0, tx0 - x0 : tx1 - x0] = mask[ty0 - top : ty1 - top, tx0 - left : tx1 - left]
    # a one-pixel dark outline keeps white digits legible on the light (yellow) end of viridis
    outline = F.max_pool2d(ink[:, None].float(), 3, 1, 1)[:, 0].bool() & ~ink
    box = torch.where(disc[:, None], rgb[:, :, None, None], frames[:, :, y0:y1, x0:x1])
    box = torch.where(outline[:, None] & disc[:, None], torch.zeros((), dtype=torch.uint8), box)
    out = frames.clone()
    out[:, :, y0:y1, x0:x1] = torch.where(ink[:, None], torch.full((), 255, dtype=torch.uint8), box)
    return out
