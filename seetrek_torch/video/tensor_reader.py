"""Frames already in memory, a uint8 ``(T, 3, H, W)`` RGB tensor, as a video source."""

from __future__ import annotations

from typing import Iterator

import torch
from torch import Tensor

from ..errors import InputError
from .source import VideoInfo, VideoSource


class TensorVideo(VideoSource):
    """Frames already in memory."""

    def __init__(self, frames: Tensor, fps: float) -> None:
        problem = None
        if frames.dtype != torch.uint8:
            problem = f"dtype must be uint8 (0-255), got {frames.dtype}"
        elif frames.ndim == 3:
            problem = f"got a (T, H, W) tensor {tuple(frames.shape)}, which looks grey; RGB (T, 3, H, W) is needed"
        elif frames.ndim != 4:
            problem = f"must have 4 dimensions (T, 3, H, W), got shape {tuple(frames.shape)}"
        elif frames.shape[1] == 1:
            problem = f"got 1 channel (grey) {tuple(frames.shape)}; RGB (T, 3, H, W) is needed"
        elif frames.shape[1] == 4:
            problem = f"got 4 channels (RGBA?) {tuple(frames.shape)}; RGB (T, 3, H, W) is needed"
        elif frames.shape[1] != 3:
            problem = f"must have 3 (RGB) channels in dimension 1, got shape {tuple(frames.shape)}"
        elif 0 in frames.shape:
            problem = f"holds no frames or no pixels, shape {tuple(frames.shape)}"
        if problem:
            raise InputError(f"video tensor: {problem}")
        super().__init__(VideoInfo(float(fps), frames.shape[0], frames.shape[2], frames.shape[3], "tensor"))
        self._frames = frames

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, None]]:
        for index in range(0, self._frames.shape[0], interval):
            yield index, self._frames[index], None

    def _read(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        return {index: self._frames[index] for index in indices}
