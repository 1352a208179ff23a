"""Image sequences as videos: a folder of images, one per frame, or a glob pattern naming them.

Scans of indoor scenes are often handed out as frames: ScanNet's ``color/0.jpg, 1.jpg, ...``, TUM RGB-D's
``rgb/1305031102.175304.png`` (named by the second they were taken), ARKitScenes' ``lowres_wide/
41069021_3051.384.png``, 7-Scenes' ``frame-000000.color.png`` next to ``frame-000000.depth.png``. Which images
are the frames, their order, and the seconds or frame numbers in their names: :mod:`.frame_names`.

- **Times**: images named by seconds are shown at them (``info.fps`` is their mean rate; the first one's
  seconds are :attr:`~.source.VideoSource.clock_start`, the clock of poses given with the frames). Images named
  by frame number go by it (:meth:`~.source.VideoSource.frame_numbers`: ``color/20.jpg`` of a ScanNet export of
  every 10th frame is frame 20, whose pose is ``pose/20.txt``) and are shown at its time at ``fps``, 30 unless
  given (ScanNet's rate; ``info.fps`` is then the mean rate of the frames there are: 3 for every 10th). Other
  names are shown one after another at ``fps``.
- **Pixels**: the EXIF orientation of a phone's photos is applied, as image viewers do; grey, palette and
  alpha images come out as RGB; 16-bit grey is rounded to 8 bits, 16-bit colour keeps Pillow's high bytes.
  Float images are refused. Every image must have the first one's size: one of another size raises when it
  is read.
- **Speed**: images decode independently, so scans decode ahead on ``threads`` daemon threads (one per core,
  at most :data:`MAX_THREADS`, unless given; a stalled read then keeps no process from exiting), two images
  each, and reads by index split their frames into groups decoded at once. A 640x480 JPEG decodes in ~2 ms.
"""

from __future__ import annotations

import os
from typing import Iterator, Sequence

import numpy as np
import torch
from PIL import Image, ImageOps
from torch import Tensor

from ..errors import VideoReadError
from ..runtime.threads import available_cores, map_ahead
from .frame_names import image_sequence, sequence_name
from .source import VideoInfo, VideoSource
from .watchdog import beat

__all__ = ["FrameFolderVideo", "MAX_THREADS"]

MAX_THREADS = 8  # threads a scan decodes on unless told: more hold more frames than they gain
_AHEAD_PER_THREAD = 2  # images a scan decodes ahead of the one it yields, per thread


class FrameFolderVideo(VideoSource):
    """The images of a folder, or those a glob pattern matches, as the frames of a video."""

    def __init__(self, path: str, fps: float, threads: int | None = None) -> None:
        self._path = path
        self._threads = threads or min(available_cores(), MAX_THREADS)
        sequence = image_sequence(path)
        self._files, self._numbers = sequence.files, sequence.numbers
        seconds = sequence.seconds
        self._clock_start = 0.0 if seconds is None else float(seconds[0])
        if self._numbers is not None:  # frames numbered at fps; gaps where an export left frames out
            spans = int(self._numbers[-1] - self._numbers[0])
            seconds = (self._numbers - self._numbers[0]).double() / fps
            fps = fps * (len(self._files) - 1) / spans if spans else fps
        elif seconds is not None:
            fps = (len(self._files) - 1) / float(seconds[-1] - seconds[0])
        self._seconds = None if seconds is None else seconds - seconds[0]
        first = _decoded_image(self._files[0])
        super().__init__(VideoInfo(float(fps), len(self._files), first.shape[1], first.shape[2], sequence_name(path)))

    @property
    def clock_start(self) -> float:
        return self._clock_start

    def frame_numbers(self, indices: Sequence[int] | Tensor) -> Tensor:
        wanted = super().frame_numbers(indices)
        return wanted if self._numbers is None else self._numbers[wanted]

    def _frame(self, index: int) -> Tensor:
        """uint8 ``(3, H, W)`` of frame ``index``, checked for the first image's size."""
        frame = _decoded_image(self._files[index])
        height, width = self.info.size
        if tuple(frame.shape[1:]) != (height, width):
            raise VideoReadError(f"{self._files[index]}: is {frame.shape[2]}x{frame.shape[1]}, the first image "
                                 f"{os.path.basename(self._files[0])} {width}x{height}: the images "
                                 f"of {self._path} must all have one size")
        return frame

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, None]]:
        indices = range(0, len(self._files), interval)
        frames = map_ahead(self._frame, indices, self._threads, self._threads * _AHEAD_PER_THREAD, "seetrek-image")
        for index, frame in zip(indices, frames):
            yield index, frame, None

    def _groups(self, indices: list[int], workers: int) -> list[list[int]]:
        """Runs of neighbouring frames, as even as they go, one per worker."""
        count = min(workers, len(indices))
        return [part.tolist() for part in np.array_split(np.asarray(indices), count)] if count > 1 else [indices]

    def _read(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        found = {}
        for index in indices:
            found[index] = self._frame(index)
            beat()
        return found

    def _times(self) -> Tensor | None:
        return self._seconds


def _decoded_image(path: str) -> Tensor:
    """uint8 ``(3, H, W)`` RGB of an image file, turned by its EXIF orientation.

    Any failure becomes a VideoReadError naming the file: besides Pillow's own errors, the plugins and patches
    of other libraries raise theirs (Ultralytics replaces ``Image.open`` with one that, on a file Pillow cannot
    identify, looks for a HEIF plugin and raises ModuleNotFoundError where there is none).
    """
    try:
        with Image.open(path) as image:
            ImageOps.exif_transpose(image, in_place=True)
            return _rgb_of(image, path)
    except VideoReadError:
        raise
    except Exception as error:  # noqa: BLE001 - see above
        raise VideoReadError(f"{path}: cannot be read as an image ({type(error).__name__}: {error})") from error


def _rgb_of(image: Image.Image, path: str) -> Tensor:
    """uint8 ``(3, H, W)`` of a decoded image: 16- and 32-bit grey rounded from 16 bits to 8, others converted
    to RGB by Pillow (which would clip 16-bit grey)."""
    if image.mode == "F":
        raise VideoReadError(f"{path}: holds floating-point samples, not a picture's 8 or 16 bits")
    if image.mode.startswith("I"):
        wide = np.asarray(image).astype(np.uint32)
        grey = ((np.clip(wide, 0, 65535) * 255 + 32767) // 65535).astype(np.uint8)
        return torch.from_numpy(grey).expand(3, *grey.shape).contiguous()
    rgb = np.array(image if image.mode == "RGB" else image.convert("RGB"))
    return torch.from_numpy(rgb).permute(2, 0, 1)
