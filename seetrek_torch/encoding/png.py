"""Lossless PNG encoding of uint8 image tensors (PIL; torchvision's codecs are deprecated)."""

from __future__ import annotations

import io
import os

import numpy as np
import torch
from PIL import Image

__all__ = ["encode_png", "decode_png", "write_png"]


def encode_png(image: torch.Tensor) -> bytes:
    """(3, H, W) uint8 RGB -> PNG bytes."""
    buffer = io.BytesIO()
    Image.fromarray(image.permute(1, 2, 0).contiguous().numpy()).save(buffer, format="PNG")
    return buffer.getvalue()


def decode_png(data: bytes) -> torch.Tensor:
    """PNG bytes -> (3, H, W) uint8 RGB."""
    with Image.open(io.BytesIO(data)) as image:
        return torch.from_numpy(np.asarray(image.convert("RGB")).copy()).permute(2, 0, 1).contiguous()


def write_png(image: torch.Tensor, path: str | os.PathLike) -> None:
    """Write (3, H, W) uint8 RGB to ``path``."""
    with open(path, "wb") as f:
        f.write(encode_png(image))
