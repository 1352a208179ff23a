"""Letterboxing frames for the detector on tensors, as Ultralytics does, and boxes mapped back to the frames."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import InputError

__all__ = ["check_frames", "letterbox", "unletterbox_boxes"]

_PAD_VALUE = 114.0  # Ultralytics' letterbox grey


def check_frames(frames: torch.Tensor) -> None:
    """Raise InputError unless ``frames`` is a non-empty uint8 (B, 3, H, W) RGB tensor."""
    if not isinstance(frames, torch.Tensor):
        raise InputError(f"frames must be a torch.Tensor (B, 3, H, W) uint8, got {type(frames).__name__}")
    if frames.dim() != 4 or frames.shape[1] != 3:
        raise InputError(f"frames must have shape (B, 3, H, W) with 3 RGB channels, got {tuple(frames.shape)}")
    if frames.dtype != torch.uint8:
        raise InputError(f"frames must be uint8 RGB in [0, 255], got dtype {frames.dtype}")
    if frames.shape[0] == 0 or frames.shape[2] == 0 or frames.shape[3] == 0:
        raise InputError(f"frames must be non-empty, got shape {tuple(frames.shape)}")


def _downscale_by_integers(frames: torch.Tensor, step_y: int, step_x: int) -> torch.Tensor:
    """Bilinear downscaling (half-pixel centres, no antialiasing) by whole factors: uint8 (B, 3, H, W)
    -> float (B, 3, H / step_y, W / step_x), the same values as ``F.interpolate(frames.float(), ...)``.

    Each output pixel's source position is then the centre of a ``step`` block: one pixel for an odd
    step, the mean of the middle two for an even one (the sums of whole grey levels are exact in float).
    Only the pixels read are converted to float: 1920x1440 to 640x480 (ARKitScenes) becomes a strided
    pick instead of a 33 MB float image interpolated.
    """

    def offsets(step: int) -> list[int]:
        middle = (step - 1) // 2
        return [middle] if step % 2 else [middle, middle + 1]

    picks = [frames[..., y::step_y, x::step_x].float() for y in offsets(step_y) for x in offsets(step_x)]
    total = picks[0]
    for pick in picks[1:]:
        total.add_(pick)
    return total.mul_(1.0 / len(picks)) if len(picks) > 1 else total


def letterbox(
    frames: torch.Tensor, size: int = 640, stride: int = 32, square: bool = False
) -> tuple[torch.Tensor, tuple[float, float], tuple[int, int]]:
    """Resize and pad frames for a YOLO detector, exactly as Ultralytics' ``LetterBox`` does.

    The long side is scaled to ``size`` (upscaling too), each side rounded half-to-even like Python's
    ``round``; the image is centred and padded with grey 114 up to the next multiple of ``stride``
    (``square=False``, Ultralytics' ``auto=True``) or up to ``size x size`` (``square=True``, for
    models with a static input). Bilinear resizing rounded to uint8 matches ``cv2.INTER_LINEAR`` up to
    one grey level.

    Args:
        frames: ``(B, 3, H, W)`` uint8 RGB.
        size: target long side in pixels.
        stride: padded sides are multiples of it.
        square: pad to ``(size, size)`` instead of the minimal rectangle.

    Returns:
        batch: ``(B, 3, h, w)`` float32 in ``[0, 1]``.
        scale: ``(scale_x, scale_y)``, resized over source size per axis; both ``~ size / max(H, W)``
            (Ultralytics maps boxes back with these per-axis gains).
        pad: ``(left, top)`` padding in pixels.
    """
    check_frames(frames)
    height, width = frames.shape[-2:]
    ratio = size / max(height, width)
    new_h, new_w = max(round(height * ratio), 1), max(round(width * ratio), 1)
    if (new_h, new_w) == (height, width):
        image = frames.float()
    else:
        if height % new_h == 0 and width % new_w == 0:
            image = _downscale_by_integers(frames, height // new_h, width // new_w)
        else:
            image = F.interpolate(frames.float(), size=(new_h, new_w), mode="bilinear", align_corners=False)
        # Rounding to integers reproduces the uint8 image that Ultralytics resizes with OpenCV (bilinear
        # weights are convex: no clamping needed).
        image = image.round_()
    pad_w, pad_h = size - new_w, size - new_h
    if not square:
        pad_w, pad_h = pad_w % stride, pad_h % stride
    # Ultralytics' split of an odd padding: the extra pixel goes right/bottom.
    left, right = round(pad_w / 2 - 0.1), round(pad_w / 2 + 0.1)
    top, bottom = round(pad_h / 2 - 0.1), round(pad_h / 2 + 0.1)
    if left or right or top or bottom:
        image = F.pad(image, (left, right, top, bottom), value=_PAD_VALUE)
    return image.div_(255.0), (new_w / width, new_h / height), (left, top)


def unletterbox_boxes(
    boxes: torch.Tensor, scale: tuple[float, float], pad: tuple[int, int], shape: tuple[int, int]
) -> torch.Tensor:
    """Map ``(n, 4)`` xyxy boxes from letterboxed pixels back to a ``shape = (H, W)`` source, clipped."""
    offset = boxes.new_tensor([pad[0], pad[1], pad[0], pad[1]])
    gain = boxes.new_tensor([scale[0], scale[1], scale[0], scale[1]])
    limit = boxes.new_tensor([shape[1], shape[0], shape[1], shape[0]])
    return ((boxes - offset) / gain).clamp_(min=torch.zeros_like(limit), max=limit)
