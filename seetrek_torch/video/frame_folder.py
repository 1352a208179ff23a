"""Image sequences as videos: a folder of images, one per frame, or a glob pattern naming them.

Scans of indoor scenes are often handed out as frames: ScanNet's ``color/0.jpg, 1.jpg, ...``, TUM RGB-D's
``rgb/1305031102.175304.png`` (named by the second they were taken), ARKitScenes' ``lowres_wide/
41069021_3051.384.png``, 7-Scenes' ``frame-000000.color.png`` next to ``frame-000000.depth.png``.

- **Which images**: the files of the folder whose suffix is an image's (:data:`IMAGE_SUFFIXES`, any case),
  hidden ones left out. Where a folder holds several numbered kinds (colour and depth frames side by side),
  it must be narrowed with a pattern (``seq-01/frame-*.color.png``), which the error names.
- **Order and times**: names that all carry a distinct decimal number (TUM's and ARKitScenes' seconds) are
  ordered by it, and the frames are shown at those times (``info.fps`` is then their mean rate; the first
  name's seconds are :attr:`~.source.VideoSource.clock_start`, the clock of poses given with the frames).
  Others are ordered by their numbers (``2.jpg`` before ``10.jpg``). Where each has a number of its own
  that rises with the order, frames go by it (:meth:`~.source.VideoSource.frame_numbers`: ``color/20.jpg``
  of a ScanNet export of every 10th frame is frame 20, whose pose is ``pose/20.txt``) and are shown at its
  time at ``fps``, 30 unless given (ScanNet's rate; ``info.fps`` is then the mean rate of the frames there
  are: 3 for every 10th); other names are shown one after another at ``fps``.
- **Pixels**: the EXIF orientation of a phone's photos is applied, as image viewers do; grey, palette and
  alpha images come out as RGB, 16-bit ones rounded to 8 bits. Every image must have the first one's size.
- **Speed**: images decode independently, so scans decode ahead on ``threads`` threads (one per core unless
  given) and reads by index split their frames into groups decoded at once. A 640x480 JPEG decodes in ~2 ms.
"""

from __future__ import annotations

import glob
import os
import re
from collections import deque
from pathlib import Path
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Iterator, Sequence

import numpy as np
import torch
from PIL import Image, ImageOps
from torch import Tensor

from ..errors import InputError, VideoReadError
from ..runtime.threads import available_cores
from .source import VideoInfo, VideoSource
from .watchdog import beat

__all__ = ["FrameFolderVideo", "IMAGE_SUFFIXES", "is_frame_sequence", "sequence_files"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
_GLOB_CHARACTERS = re.compile(r"[*?\[]")
_NUMBER = re.compile(r"(\d+)")  # a group: split() keeps the numbers
_SECONDS = re.compile(r"\d+\.\d+")
_VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".ts", ".mts")
_AHEAD_PER_THREAD = 2  # images a scan decodes ahead of the one it yields, per thread


def is_frame_sequence(path: str) -> bool:
    """Whether ``path`` names an image sequence: a folder, or a glob pattern that is not itself a file's name."""
    return os.path.isdir(path) or (not os.path.exists(path) and _GLOB_CHARACTERS.search(path) is not None)


class FrameFolderVideo(VideoSource):
    """The images of a folder, or those a glob pattern matches, as the frames of a video."""

    def __init__(self, path: str, fps: float = 30.0, threads: int | None = None) -> None:
        if not fps > 0:
            raise InputError(f"{path}: fps must be > 0, got {fps}")
        self._path = path
        self._threads = threads or available_cores()
        files, seconds = sequence_files(path)
        self._clock_start = 0.0 if seconds is None else float(seconds[0])
        self._numbers = _numbers_in_names(files) if seconds is None else None
        if self._numbers is not None:  # frames numbered at fps; gaps where an export left frames out
            spans = int(self._numbers[-1] - self._numbers[0])
            seconds = (self._numbers - self._numbers[0]).double() / fps
            fps = fps * (len(files) - 1) / spans if spans else fps
        elif seconds is not None and len(files) > 1:
            fps = (len(files) - 1) / float(seconds[-1] - seconds[0])
        self._seconds = None if seconds is None else seconds - seconds[0]
        self._files = files
        first = _decoded_image(files[0])
        self._size = tuple(first.shape[1:])
        name = os.path.join(*Path(os.path.normpath(path)).parts[-2:])  # "scene0000_00/color", not "color"
        super().__init__(VideoInfo(float(fps), len(files), first.shape[1], first.shape[2], name))

    @property
    def files(self) -> list[str]:
        """The image of each frame, in frame order."""
        return list(self._files)

    @property
    def clock_start(self) -> float:
        return self._clock_start

    def frame_numbers(self, indices: Sequence[int] | Tensor) -> Tensor:
        wanted = super().frame_numbers(indices)
        return wanted if self._numbers is None else self._numbers[wanted]

    def _frame(self, index: int) -> Tensor:
        """uint8 ``(3, H, W)`` of frame ``index``, checked for the first image's size."""
        frame = _decoded_image(self._files[index])
        if tuple(frame.shape[1:]) != self._size:
            raise VideoReadError(f"{self._files[index]}: is {frame.shape[2]}x{frame.shape[1]}, the first image "
                                 f"{os.path.basename(self._files[0])} {self._size[1]}x{self._size[0]}: the images "
                                 f"of {self._path} must all have one size")
        return frame

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, None]]:
        indices = iter(range(0, len(self._files), interval))
        pending: deque[tuple[int, Future]] = deque()
        with ThreadPoolExecutor(self._threads, thread_name_prefix="seetrek-image") as pool:
            try:
                while True:
                    while len(pending) < self._threads * _AHEAD_PER_THREAD:
                        index = next(indices, None)
                        if index is None:
                            break
                        pending.append((index, pool.submit(self._frame, index)))
                    if not pending:
                        return
                    index, frame = pending.popleft()
                    yield index, frame.result(), None
            finally:
                for _, frame in pending:
                    frame.cancel()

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


def sequence_files(path: str) -> tuple[list[str], Tensor | None]:
    """The images of a folder or a pattern in frame order, and float64 ``(T,)`` the seconds in their names
    (None: the names carry none, and the images are ordered by their numbers).

    Raises:
        VideoReadError: no images, or a folder of several numbered kinds.
    """
    files = _image_files(path)
    seconds = _seconds_in_names(files)
    if seconds is None:
        return sorted(files, key=_natural_key), None
    order = np.argsort(seconds, kind="stable")
    return [files[i] for i in order], torch.from_numpy(np.asarray(seconds)[order])


def _image_files(path: str) -> list[str]:
    """The image files of a folder or a pattern, unordered; a VideoReadError where there are none, or where a
    folder holds several numbered kinds."""
    if os.path.isdir(path):
        entries = [entry for entry in os.scandir(path) if not entry.name.startswith(".")]
        files = [entry.path for entry in entries if entry.is_file() and _is_image(entry.name)]
        if not files:
            raise VideoReadError(f"{path}: is a folder without images ({', '.join(IMAGE_SUFFIXES)}){_what_else(entries)}")
        _check_one_kind(path, files)
        return files
    files = [name for name in glob.glob(path) if os.path.isfile(name) and _is_image(name)]
    if not files:
        raise VideoReadError(f"{path}: no such file, and as a pattern it matches no image "
                             f"({', '.join(IMAGE_SUFFIXES)})")
    return files


def _is_image(name: str) -> bool:
    return name.lower().endswith(IMAGE_SUFFIXES)


def _what_else(entries: list[os.DirEntry]) -> str:
    """What a folder without images holds instead, for its error."""
    folders = sorted(entry.name for entry in entries if entry.is_dir())
    videos = sorted(entry.name for entry in entries if entry.is_file() and entry.name.lower().endswith(_VIDEO_SUFFIXES))
    if videos:
        return f"; it holds {len(videos)} video file(s) ({', '.join(videos[:3])}): open each one"
    if folders:
        return f"; its folders: {', '.join(folders[:8])}"
    return ""


def _check_one_kind(folder: str, files: list[str]) -> None:
    """A VideoReadError if more than one kind of numbered name (digits aside) holds several images."""
    kinds: dict[str, list[str]] = {}  # by the pattern in lower case: the names of each kind
    for name in files:
        pattern = _NUMBER.sub("*", os.path.basename(name))
        kinds.setdefault(pattern.lower(), []).append(pattern)
    several = sorted((names for names in kinds.values() if len(names) > 1), key=lambda names: (-len(names), min(names)))
    if len(several) > 1:
        listed = ", ".join(f"{min(names)} ({len(names)})" for names in several[:4])
        raise VideoReadError(f"{folder}: holds images of several kinds: {listed}; name the frames' kind with a "
                             f"pattern, such as {os.path.join(folder, min(several[0]))!r}")


def _seconds_in_names(files: list[str]) -> list[float] | None:
    """The last decimal number of each file's name without its suffix, where every name has one and no two are
    equal (TUM's and ARKitScenes' seconds); else None."""
    seconds = []
    for name in files:
        found = _SECONDS.findall(os.path.splitext(os.path.basename(name))[0])
        if not found:
            return None
        seconds.append(float(found[-1]))
    return seconds if len(set(seconds)) == len(seconds) else None


def _numbers_in_names(files: list[str]) -> Tensor | None:
    """long ``(T,)`` the last whole number of each name without its suffix (ScanNet's ``20.jpg``, 7-Scenes'
    ``frame-000020.color.png``), where every name in frame order has one and they rise; else None."""
    numbers = []
    for name in files:
        found = _NUMBER.findall(os.path.splitext(os.path.basename(name))[0])
        if not found:
            return None
        numbers.append(int(found[-1]))
    rising = all(after > before for before, after in zip(numbers, numbers[1:]))
    return torch.tensor(numbers, dtype=torch.long) if rising else None


def _natural_key(name: str) -> list[tuple[int, int | str]]:
    """Sort key of a file name whose digit runs compare as numbers: ``2.jpg`` before ``10.jpg``."""
    return [(0, int(part)) if part.isdigit() else (1, part)
            for part in _NUMBER.split(os.path.basename(name)) if part]


def _decoded_image(path: str) -> Tensor:
    """uint8 ``(3, H, W)`` RGB of an image file, turned by its EXIF orientation."""
    try:
        with Image.open(path) as image:
            ImageOps.exif_transpose(image, in_place=True)
            return _rgb_of(image)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as error:
        raise VideoReadError(f"{path}: cannot be read as an image ({error})") from error


def _rgb_of(image: Image.Image) -> Tensor:
    """uint8 ``(3, H, W)`` of a decoded image: 16- and 32-bit grey rounded from 16 bits to 8, others converted
    to RGB by Pillow (which would clip 16-bit grey)."""
    if image.mode.startswith("I"):
        wide = np.asarray(image).astype(np.uint32)
        grey = ((np.clip(wide, 0, 65535) * 255 + 32767) // 65535).astype(np.uint8)
        return torch.from_numpy(grey).expand(3, *grey.shape).contiguous()
    rgb = np.array(image if image.mode == "RGB" else image.convert("RGB"))
    return torch.from_numpy(rgb).permute(2, 0, 1)
