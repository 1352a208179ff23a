"""What every reader gives: a video's :class:`VideoInfo`, sampled scans in chunks, and reads by index."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass, replace
from typing import Callable, Iterator, Sequence, TypeVar

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError, VideoReadError
from .grey import grey_frames
from .watchdog import first_item, watched


_T = TypeVar("_T")

STEADY_S = 0.001  # timestamps this close to frame / fps are a constant rate (Matroska rounds them to 1 ms)


@dataclass(frozen=True)
class VideoInfo:
    """What is known about a video.

    Attributes:
        fps: frames per second (30 for a tensor unless given).
        num_frames: frame count; the container's claim until a full scan (PyAV: its frame packets that are
            shown, counted on opening; decord: the count it states), the decoded count after it.
        height: frame height in pixels, as shown (after the display matrix and sample aspect ratio).
        width: frame width in pixels, as shown.
        name: file name, or ``"tensor"``.
    """

    fps: float
    num_frames: int
    height: int
    width: int
    name: str

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self.height, self.width


class VideoSource:
    """Frames of one video; make one with :func:`open_video`. Usable as a context manager."""

    def __init__(self, info: VideoInfo) -> None:
        self._info = info
        self._abandoned = False

    @property
    def info(self) -> VideoInfo:
        """The video's :class:`VideoInfo`."""
        return self._info

    def iter_sampled(self, interval: int, chunk_size: int = 8) -> Iterator[tuple[Tensor, Tensor]]:
        """Stream every ``interval``-th frame (indices 0, interval, 2 interval, ...) in chunks.

        Only one chunk is held at a time. A scan that runs to the end sets ``info.num_frames`` to the
        number of frames actually decoded (where frames are known by their pts, the decoder skips those
        that are neither sampled nor referenced by others; they count as decoded).

        Args:
            interval: the sampling step N, >= 1.
            chunk_size: frames per yielded chunk, >= 1 (the last chunk may be shorter).

        Yields:
            ``(indices, frames)``: long ``(B,)`` source frame indices and uint8 ``(B, 3, H, W)`` RGB.
        """
        for indices, frames, _ in self._chunks(interval, chunk_size, None):
            yield indices, frames

    def iter_sampled_with_grey(self, interval: int, grey_size: tuple[int, int],
                               chunk_size: int = 8) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
        """:meth:`iter_sampled`, each frame also as grey at ``grey_size``, for odometry.

        PyAV files take the grey from FFmpeg, which scales the luma plane in C (~0.5 against ~1.8 ms per
        640x480 frame in torch, ~1 against ~25 ms per 1920x1440 one); the first frame of each format,
        size and colour tags is checked against :func:`~seetrek_torch.video.grey.grey_frames` of its RGB
        (within 0.01 on average and 0.02 in every row and column), and frames that fail, of another
        size, or from other readers get that instead.

        Args:
            interval, chunk_size: as for :meth:`iter_sampled`.
            grey_size: ``(h, w)`` of the grey frames.

        Yields:
            ``(indices, frames, grey)``: as :meth:`iter_sampled`, and float ``(B, 1, h, w)`` grey in [0, 1].
        """
        if not (isinstance(grey_size, tuple) and len(grey_size) == 2
                and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in grey_size)):
            raise InputError(f"{self._info.name}: grey_size must be a (height, width) tuple of ints >= 1, "
                             f"got {grey_size!r}")
        yield from self._chunks(interval, chunk_size, grey_size)

    def _chunks(self, interval: int, chunk_size: int,
                grey_size: tuple[int, int] | None) -> Iterator[tuple[Tensor, Tensor, Tensor | None]]:
        for value, label in ((interval, "interval"), (chunk_size, "chunk_size")):
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise InputError(f"{self._info.name}: {label} must be an int >= 1, got {value!r}")
        self._check_usable()
        chunk: list[tuple[int, Tensor, Tensor | None]] = []
        with closing(self._watched(lambda: self._scan(interval, grey_size))) as scanned:
            for picture in scanned:
                chunk.append(picture)
                if len(chunk) == chunk_size:
                    yield stacked(chunk, grey_size)
                    chunk = []
        if chunk:
            yield stacked(chunk, grey_size)

    def read(self, indices: Sequence[int] | Tensor) -> Tensor:
        """Frames by source index, at source resolution, in the order asked (repeats allowed).

        Args:
            indices: ``(K,)`` frame indices in ``[0, info.num_frames)``.

        Returns:
            uint8 ``(K, 3, H, W)`` RGB.
        """
        wanted = index_list(indices, self._info)
        unique = sorted(set(wanted))
        self._check_usable()
        found = self._read_in_groups(unique) if unique else {}
        missing = [index for index in unique if index not in found]
        if missing:
            raise InputError(f"{self._info.name}: frame(s) {missing[:5]} could not be decoded, though the "
                             f"container claims {self._info.num_frames} frames")
        if not wanted:
            return torch.empty(0, 3, self._info.height, self._info.width, dtype=torch.uint8)
        return torch.stack([found[index] for index in wanted])

    def frame_times(self, indices: Sequence[int] | Tensor) -> Tensor:
        """When frames are shown, in seconds from the first frame.

        A file's frames are shown at their timestamps, which a phone spaces unevenly (a variable frame rate: it
        slows down in dim light), so there the frame number over ``info.fps`` (the mean rate) can be a second
        off. Where the reader knows the timestamps, a frame gets its own; one past them (a container that
        claims more frames than it holds) follows the last at ``info.fps``. Timestamps that all lie within
        :data:`STEADY_S` of ``frame / fps`` are a constant rate, rounded to the container's time base: those
        frames get exactly ``frame / fps``, as do a tensor's and those of a stream whose timestamps do not
        order its frames.

        Args:
            indices: ``(K,)`` frame indices in ``[0, info.num_frames)``.

        Returns:
            float64 ``(K,)`` seconds.
        """
        wanted = torch.tensor(index_list(indices, self._info), dtype=torch.long)
        counted = wanted.double() / self._info.fps
        self._check_usable()
        times = first_item(self._watched(lambda: iter((self._times(),))))
        if times is None or len(times) == 0 or not bool((times[1:] > times[:-1]).all()):
            return counted
        steady = torch.arange(len(times), dtype=torch.float64) / self._info.fps
        if float((times - steady).abs().max()) <= STEADY_S:
            return counted
        last = len(times) - 1
        return times[wanted.clamp(max=last)] + (wanted - last).clamp(min=0).double() / self._info.fps

    def frame_numbers(self, indices: Sequence[int] | Tensor) -> Tensor:
        """The numbers frames go by in the files that come with the video: a frame's index, but where images
        are named by frame number, that number (ScanNet exported every 10th frame: ``color/20.jpg``, index 2,
        is frame 20, whose pose is ``pose/20.txt``).

        Args:
            indices: ``(K,)`` frame indices in ``[0, info.num_frames)``.

        Returns:
            long ``(K,)``.
        """
        return torch.tensor(index_list(indices, self._info), dtype=torch.long)

    @property
    def clock_start(self) -> float:
        """The first frame's time on the clock of the files that come with the video, in seconds: 0, but the
        seconds the first image is named by (TUM RGB-D's ``rgb/1305031102.175304.png``, the clock of its
        ``groundtruth.txt``). :meth:`frame_times` count from it."""
        return 0.0

    def close(self) -> None:
        """Release the decoder; reading again reopens it."""

    def __enter__(self) -> "VideoSource":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _read_in_groups(self, indices: list[int]) -> dict[int, Tensor]:
        """:meth:`_read` of each of :meth:`_groups`, the groups at once, each on a watched thread of its own.

        One decoder per torch thread of the caller: one in a DataLoader worker, whose torch has one thread.
        Decoders of groups read at once get one FFmpeg thread each: the groups are the parallelism.
        """
        workers = torch.get_num_threads()
        groups = first_item(self._watched(lambda: iter((self._groups(indices, workers),))))

        def read_group(group: list[int]) -> dict[int, Tensor]:
            return first_item(self._watched(lambda: iter((self._read(group, len(groups) > 1),))))

        if len(groups) == 1:
            return read_group(groups[0])
        found: dict[int, Tensor] = {}
        with ThreadPoolExecutor(len(groups), thread_name_prefix="seetrek-read") as pool:
            for part in pool.map(read_group, groups):
                found.update(part)
        return found

    def _groups(self, indices: list[int], workers: int) -> list[list[int]]:
        """Sorted, unique indices split into at most ``workers`` groups that decode independently."""
        return [indices]

    def _watched(self, job: Callable[[], Iterator[_T]]) -> Iterator[_T]:
        """The items of ``job()``, produced on a watched thread; a stall marks this source abandoned."""
        return watched(job, self._info.name, on_stall=self._abandon)

    def _abandon(self) -> None:
        # the stalled thread may still hold and change this source's decoder state
        self._abandoned = True

    def _check_usable(self) -> None:
        if self._abandoned:
            raise VideoReadError(f"{self._info.name}: its decoder stalled earlier and was abandoned")

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, Tensor | None]]:
        """``(index, uint8 (3, H, W), grey)`` of every ``interval``-th frame; updates the count at the end.

        ``grey``: float ``(1, h, w)`` at ``grey_size`` where the decoder makes it, else None.
        """
        raise NotImplementedError

    def _read(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        """uint8 ``(3, H, W)`` of each sorted, unique index; an index that cannot be decoded is left out.

        ``concurrent``: other groups of the same read decode at the same time.
        """
        raise NotImplementedError

    def _times(self) -> Tensor | None:
        """float64 ``(N,)`` timestamps in seconds from the first frame's, of the frames in the order shown, where
        the reader knows them (None: it does not)."""
        return None

    def _set_count(self, num_frames: int) -> None:
        self._info = replace(self._info, num_frames=num_frames)


def stacked(chunk: list[tuple[int, Tensor, Tensor | None]],
             grey_size: tuple[int, int] | None) -> tuple[Tensor, Tensor, Tensor | None]:
    """(indices, frames, grey) of a chunk of scanned pictures; grey the decoder did not make is made here."""
    indices, frames, greys = zip(*chunk)
    rgb = torch.stack(frames)
    if grey_size is None:
        return torch.tensor(indices), rgb, None
    grey = [g if g is not None else grey_frames(f[None], grey_size)[0] for f, g in zip(frames, greys)]
    return torch.tensor(indices), rgb, torch.stack(grey)


def index_list(indices: Sequence[int] | Tensor, info: VideoInfo) -> list[int]:
    """Validated frame indices as a list of ints."""
    if isinstance(indices, Tensor):
        if indices.ndim != 1 or indices.dtype.is_floating_point or indices.dtype == torch.bool:
            raise InputError(f"{info.name}: indices must be a 1-D integer tensor, got {indices.dtype} "
                             f"of shape {tuple(indices.shape)}")
        wanted = indices.tolist()
    else:
        wanted = list(indices)
        if not all(isinstance(index, (int, np.integer)) and not isinstance(index, bool) for index in wanted):
            raise InputError(f"{info.name}: indices must be integers, got {wanted[:5]}")
        wanted = [int(index) for index in wanted]
    bad = [index for index in wanted if not 0 <= index < info.num_frames]
    if bad:
        raise InputError(f"{info.name}: frame index {bad[0]} is out of range [0, {info.num_frames})")
    return wanted
