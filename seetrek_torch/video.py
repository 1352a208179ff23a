"""Video reading: a file or frame tensor as a stream of sampled frames, plus random access by index.

``reader="auto"`` scans and reads with PyAV: the faster streaming scan of ``examples/data/room.mp4`` (600
frames at 640x480, every 4th frame, 2 cores: PyAV with threaded decoding 0.85 s, decord 1.12 s), and reads
by index whose groups of pictures (GOPs) decode in parallel, one decoder per torch thread: the 8 keyframes
of a 2-minute 640x480 walk in ~0.8 s against ~1.3 s with decord (~1.2 s with one decoder), pixel for
pixel the same frames. Where a seek lands past the keyframe asked for (MPEG-TS seeks by byte position),
reads decode from the start instead. Where every frame has a pts of its own, PyAV scans let FFmpeg skip
the frames that are neither sampled nor referenced by others (2-minute walk at N = 4: 2,511 of 3,600
frames decoded, 5.6 against 6.7 CPU-s). Where a stream with B-frames carries its decode timestamps as pts
(a muxer bug of real files, OpenCV's sample ``box.mp4`` among them: pts that never decrease in decode
order on a stream whose decoder reorders frames, confirmed where the decoder's first 16 frames come out
with pts out of order; x264 streams that allow B-frames but used none keep the fast paths), the rank of a
pts is not the frame's place: the first scan of such a file decodes every frame and counts them in the
decoder's output order, the order players show, reads before it decode from the start, and later scans
and reads know each frame by the pts it carried in that scan. So too where the decoder gives pts out of
order on packets whose pts look right (OpenCV's ``Megamind.avi``, DivX packed B-frames: 1, 2, 3, 5, 4,
...), found by the first scan, whose first 16 frames are decoded without skipping and checked, or by a
read, whose frames must come out at consecutive places; there the packets' pts may not be those of the
frames they label (Megamind's are not), so later scans decode every frame too. Scans for odometry
(:meth:`VideoSource.iter_sampled_with_grey`) take each frame's grey from FFmpeg's luma plane, scaled in C,
instead of from its RGB in torch.
``reader="decord"`` (the reader of MLLM tooling) trusts the container's frame count and loops forever in
native code on a frame past the real end (dmlc/decord#373) until a scan has measured the count.

Frames of files come out as players show them, once, at decoding (:mod:`~seetrek_torch.orientation`): the
display matrix's quarter turns and mirrors (a phone video stored 384x288 and shown upright comes out 288
wide and 384 tall), and the sample aspect ratio, stretched to square pixels (4:3 pixels stored 288x288 come
out 384x288). Everything downstream sees the shown frames: :class:`VideoInfo`'s size, the RGB of scans and
reads, and the grey of scans for odometry (stretched from the stored luma in FFmpeg's one resampling to
the unturned grey size, then turned like the RGB). Turns are tensor transposes and flips, not resampling;
frames of files shown as stored take the same path as ever. decord gets such files wrong, so
``reader="decord"`` reads them with PyAV (a file decord reads right costs one PyAV frame decode more to
open). decord's reads by index land on neighbouring frames of streams with B-frames that carry decode
timestamps as pts, so ``reader="decord"`` reads those with PyAV too (which costs a file with B-frames
demuxing a packet or two more to open, and one whose pts look like decode timestamps decoding its first
16 frames). decord's reads land a frame off on ``Megamind.avi`` too, which ``reader="decord"`` does not
look for. Tensors are taken as shown.

Every open, scan and read of a file runs on a watched thread: a decoder that produces no frame (and a demuxer
no packet) for :func:`decode_timeout` seconds, a stalled network mount or a decoder stuck in a loop, is
abandoned with a VideoReadError instead of hanging a DataLoader worker or a batch run.
"""

from __future__ import annotations

import itertools
import os
import queue
import sys
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass, replace
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

import av
from av.video.reformatter import VideoReformatter
import numpy as np
import torch
from torch import Tensor

from .errors import InputError, VideoReadError
from .grey import grey_frames
from .orientation import Display, display_of

__all__ = ["VideoInfo", "VideoSource", "open_video", "READERS", "decode_timeout", "stalled_decoders",
           "DECODE_TIMEOUT_ENV"]

READERS = ("auto", "decord", "pyav")
DECODE_TIMEOUT_ENV = "SEETREK_DECODE_TIMEOUT"
_DEFAULT_DECODE_TIMEOUT = 60.0
_T = TypeVar("_T")
_GREY16 = "gray16le" if sys.byteorder == "little" else "gray16be"  # read back as native uint16


@dataclass(frozen=True)
class VideoInfo:
    """What is known about a video.

    Attributes:
        fps: frames per second (30 for a tensor unless given).
        num_frames: frame count; the container's claim until a full scan, the decoded count after it.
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
        size and colour tags is checked against :func:`~seetrek_torch.grey.grey_frames` of its RGB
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
                    yield _stacked(chunk, grey_size)
                    chunk = []
        if chunk:
            yield _stacked(chunk, grey_size)

    def read(self, indices: Sequence[int] | Tensor) -> Tensor:
        """Frames by source index, at source resolution, in the order asked (repeats allowed).

        Args:
            indices: ``(K,)`` frame indices in ``[0, info.num_frames)``.

        Returns:
            uint8 ``(K, 3, H, W)`` RGB.
        """
        wanted = _index_list(indices, self._info)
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
        groups = _first(self._watched(lambda: iter((self._groups(indices, workers),))))

        def read_group(group: list[int]) -> dict[int, Tensor]:
            return _first(self._watched(lambda: iter((self._read(group, len(groups) > 1),))))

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
        return _watched(job, self._info.name, on_stall=self._abandon)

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

    def _set_count(self, num_frames: int) -> None:
        self._info = replace(self._info, num_frames=num_frames)


def open_video(video: str | os.PathLike | Tensor, reader: str = "auto", fps: float = 30.0,
               decoder_threads: int | None = None) -> VideoSource:
    """Open a video file or wrap a frame tensor.

    Args:
        video: a path, or a uint8 ``(T, 3, H, W)`` RGB tensor.
        reader: ``"auto"`` or ``"pyav"`` (PyAV scans and reads), or ``"decord"`` (which trusts the
            container's frame count until a scan has measured it; PyAV reads files whose frames are not
            shown as stored, which decord turns wrongly, and streams with B-frames whose pts are their decode
            timestamps, whose frames decord reads by index wrongly); ignored for a tensor.
        fps: frame rate of a tensor (files carry their own).
        decoder_threads: FFmpeg threads of PyAV's decoder; None lets FFmpeg choose (one per core).

    Raises:
        InputError: a tensor of the wrong dtype or shape, or an unknown reader.
        VideoReadError: a file that is missing, empty, a directory, unreadable, or holds no frames.
    """
    if reader not in READERS:
        raise InputError(f"open_video: reader must be one of {READERS}, got {reader!r}")
    if decoder_threads is not None and not (isinstance(decoder_threads, int) and decoder_threads >= 1):
        raise InputError(f"open_video: decoder_threads must be None or an int >= 1, got {decoder_threads!r}")
    if isinstance(video, Tensor):
        return _TensorVideo(video, fps)
    if not isinstance(video, (str, os.PathLike)):
        raise InputError(f"open_video: expected a path or a uint8 (T, 3, H, W) tensor, got {type(video).__name__}")
    path = os.fspath(video)
    if not os.path.exists(path):
        raise VideoReadError(f"{path}: no such file")
    if os.path.isdir(path):
        raise VideoReadError(f"{path}: is a directory, not a video file")
    if os.path.getsize(path) == 0:
        raise VideoReadError(f"{path}: the file is empty (0 bytes)")
    if reader == "decord":
        return _first(_watched(lambda: iter((_decord_unless_turned(path, decoder_threads),)), path))
    return _first(_watched(lambda: iter((_PyAVVideo(path, decoder_threads),)), path))


def _decord_unless_turned(path: str, threads: int | None) -> VideoSource:
    """decord's reader, or PyAV's for a file decord gets wrong (0.6).

    A file not shown as stored: decord ignores the sample aspect ratio and mirrors (a left-right mirror
    comes out turned by a half turn instead), and gives frames of a quarter turn four channels of scrambled
    pixels. Asking PyAV costs opening the file and decoding one frame (~20 ms at 640x480).

    A stream with B-frames whose pts are its decode timestamps (:func:`_pts_in_decode_order`): decord's
    scans decode in order, but its reads by index seek by pts and land a frame or two off (frame 37 of
    OpenCV's box.mp4 is its frame 35). Asking PyAV costs, for a stream with B-frames, demuxing on past the
    first frame up to the first pts lower than one before it (the next packet or two; every packet of such
    a file, and then decoding its first frames to see their pts come out of order: a stream that may
    reorder but used no B-frame keeps decord).
    """
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            stream.thread_count = 1
            packets, timestamps, first = _demux(container), [], None
            for packet in packets:  # container.decode(stream), noting the pts of the frames' packets
                if packet.size and not packet.is_discard:
                    timestamps.append(packet.pts)
                frames = packet.decode()
                if frames:
                    first = frames[0]
                    break
            display = display_of(first, stream, path) if first is not None else Display()
            later = (packet.pts for packet in packets if packet.size and not packet.is_discard)
            misordered = display.is_plain and first is not None and _pts_in_decode_order(
                stream.codec_context.has_b_frames, itertools.chain(timestamps, later))
        if misordered:  # confirmed where the decoder's output reorders them (not where no B-frame was used)
            with av.open(path) as container:
                container.streams.video[0].thread_count = 1
                misordered = _pts_decrease(itertools.islice(container.decode(video=0), _CHECKED_FRAMES))
    except (av.FFmpegError, UnicodeDecodeError, IndexError):  # decord reports what it makes of the file
        display, misordered = Display(), False
    return _DecordVideo(path) if display.is_plain and not misordered else _PyAVVideo(path, threads)


class _TensorVideo(VideoSource):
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
        elif not fps > 0:
            problem = f"fps must be > 0, got {fps}"
        if problem:
            raise InputError(f"video tensor: {problem}")
        super().__init__(VideoInfo(float(fps), frames.shape[0], frames.shape[2], frames.shape[3], "tensor"))
        self._frames = frames

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, None]]:
        for index in range(0, self._frames.shape[0], interval):
            yield index, self._frames[index], None

    def _read(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        return {index: self._frames[index] for index in indices}


class _PyAVVideo(VideoSource):
    """A file decoded with PyAV (FFmpeg), each scan or read on a freshly opened container."""

    def __init__(self, path: str, threads: int | None = None) -> None:
        self._path = path
        self._threads = threads
        # pts and keyframe flag of every frame, in presentation order; from a finished scan (the pts each
        # frame carried, in the order the decoder gave them), or from demuxing on the first read when no scan
        # came first (sorted pts; None where no pts or the pts are decode timestamps, see _index_packets).
        self._timestamps: list[int | None] | None = None
        self._keyframes: list[bool] | None = None
        self._seeks_land = True  # False once a seek landed past its keyframe (MPEG-TS): reads decode from the start
        # whether packets' pts are decode timestamps (box.mp4, from _index_packets), and whether scans may skip
        # frames by their packets' pts: not where a scan saw the decoder's pts out of order on other streams
        # (Megamind.avi's packed B-frames: its packets' pts are not the frames' they label)
        self._pts_are_decode_order = False
        self._skipping_is_safe = True
        with self._open() as container:
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.guessed_rate or stream.base_rate
            if not rate:
                raise VideoReadError(f"{path}: the video stream has no frame rate")
            first = next(self._decode(container), None)
            if first is None:
                raise VideoReadError(f"{path}: no video frame could be decoded")
            count = stream.frames or _count_from_duration(container, stream, float(rate))
            display = display_of(first, stream, path)
        # Frames are converted at their stretched size, then turned by _display (None: shown as stored).
        self._stored_size = (first.height, first.width)
        self._stretched_size = display.stretched_size(first.height, first.width)
        self._display = None if display.is_plain else display
        # frames of the stream's own format, size and colour tags convert straight to planes when that is exact
        self._planar_kind = _colour_kind(first) if _planar_conversion_is_exact(first) else None
        self._grey_faithful: dict[tuple, bool] = {}  # by format, colour tags and grey size, see _grey
        name = os.path.basename(path)
        height, width = display.shown_size(*self._stored_size)
        super().__init__(VideoInfo(float(rate), count or self._demux_count(), height, width, name))

    def _open(self, one_thread: bool = False) -> av.container.InputContainer:
        """Open the file with threaded decoding of its first video stream (one FFmpeg thread if ``one_thread``)."""
        try:
            container = av.open(self._path)
        except (av.FFmpegError, UnicodeDecodeError) as error:
            raise VideoReadError(f"{self._path}: cannot be read as a video ({error})") from error
        if not container.streams.video:
            container.close()
            raise VideoReadError(f"{self._path}: the file has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        threads = 1 if one_thread else self._threads
        if threads is not None:
            stream.thread_count = threads
        return container

    def _decode(self, container: av.container.InputContainer,
                skippable: Callable[[av.Packet], bool] | None = None) -> Iterator[av.VideoFrame]:
        """Decoded frames until the end, or until the first damaged packet of a truncated or corrupt file.

        ``skippable(packet)``: whether the decoder may skip the packet's frame if no other frame
        references it (FFmpeg's ``skip_frame``, set packet by packet).
        """
        stream = container.streams.video[0]
        try:
            if skippable is None:
                frames = container.decode(stream)
            else:
                frames = self._decode_packets(_demux(container), stream.codec_context, skippable)
            for frame in frames:
                _beat()
                yield frame
        except av.FFmpegError as error:
            warnings.warn(f"{self._path}: decoding stopped early ({error})", stacklevel=3)

    @staticmethod
    def _decode_packets(packets: Iterator[av.Packet], context: av.codec.context.CodecContext,
                        skippable: Callable[[av.Packet], bool]) -> Iterator[av.VideoFrame]:
        """The frames of ``packets``, FFmpeg's ``skip_frame`` set for each packet before it is sent."""
        for packet in packets:
            context.skip_frame = "NONREF" if skippable(packet) else "DEFAULT"
            yield from packet.decode()

    def _rgb(self, frame: av.VideoFrame, reformatter: VideoReformatter) -> Tensor:
        """uint8 ``(3, H, W)`` as shown; a frame of another size (a mid-stream resolution change) is rescaled,
        an anamorphic one stretched, in FFmpeg's scaler."""
        height, width = self._stretched_size
        if (frame.height, frame.width) == (height, width) and _colour_kind(frame) == self._planar_kind:
            rgb = _planar_rgb(frame, reformatter)
        else:
            rgb = _packed_rgb(frame, height, width, reformatter)
        return rgb if self._display is None else self._display.turn(rgb)

    def _grey(self, frame: av.VideoFrame, rgb: Tensor, size: tuple[int, int] | None,
              reformatter: VideoReformatter) -> Tensor | None:
        """FFmpeg's grey of ``frame`` at ``size``, float ``(1, h, w)`` as shown (stretched from the stored frame
        in the one resampling, then turned); None for a frame of another size, or when the first frame of its
        format and colour tags had a grey unfaithful to its RGB ``rgb``."""
        if size is None or (frame.height, frame.width) != self._stored_size:
            return None
        kind = (*_colour_kind(frame), size)
        if self._grey_faithful.get(kind) is False:
            return None
        if self._display is None:
            grey = _decoder_grey(frame, size, reformatter)
        else:
            grey = self._display.turn(_decoder_grey(frame, self._display.unturned_size(size), reformatter))
        if kind not in self._grey_faithful:
            self._grey_faithful[kind] = _grey_is_faithful(grey, rgb)
        return grey if self._grey_faithful[kind] else None

    def _pictures(self, grey_size: tuple[int, int] | None) -> Callable[[av.VideoFrame], tuple[Tensor, Tensor | None]]:
        """A scan's conversion of each frame to RGB and grey, each through an FFmpeg context of its own
        kept from frame to frame: PyAV's ``frame.reformat`` makes a context per frame, and a frame's two
        conversions then rebuild it each time (a 640x480 frame's scaled grey after its RGB: 0.8 against
        0.13 ms)."""
        to_rgb, to_grey = VideoReformatter(), VideoReformatter()

        def convert(frame: av.VideoFrame) -> tuple[Tensor, Tensor | None]:
            rgb = self._rgb(frame, to_rgb)
            return rgb, self._grey(frame, rgb, grey_size, to_grey)

        return convert

    def _demux_count(self) -> int:
        """Frame count from the packets, for containers that state neither count nor duration."""
        with self._open() as container:
            return sum(1 for packet in _demux(container) if packet.size)

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, Tensor | None]]:
        after = -1  # frames up to this index were yielded already
        if interval > 1 and self._timestamps_identify_frames() and self._skipping_is_safe:
            after = yield from self._scan_skipping(interval, grey_size)
            if after is None:
                return
            if self._timestamps_identify_frames():  # else the first frames showed the pts ranks are not places
                warnings.warn(f"{self._path}: a decoded frame's timestamp is not among its packets'; the scan "
                              f"goes on decoding every frame", stacklevel=3)
        timestamps, keyframes = [], []
        convert = self._pictures(grey_size)
        with self._open() as container:
            for index, frame in enumerate(self._decode(container)):
                timestamps.append(frame.pts)
                keyframes.append(bool(frame.key_frame))
                if index % interval == 0 and index > after:
                    yield index, *convert(frame)
        self._timestamps, self._keyframes = timestamps, keyframes
        if None not in timestamps and timestamps != sorted(timestamps) and not self._pts_are_decode_order:
            self._skipping_is_safe = False
        self._set_count(len(timestamps))

    def _scan_skipping(self, interval: int,
                       grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, Tensor | None]]:
        """The scan for frames known by their packets' pts: the decoder skips the frames that neither are
        sampled nor serve as references (a third of an x264 stream with B-frames; 2-minute 640x480 walk at
        N = 4: 3.8 against 4.7 CPU-s). Each frame's index is the place of its pts among ``_timestamps``: the
        rank of its pts, or, after a scan of every frame, its place in that scan (for pts out of order).

        The first :data:`_CHECKED_FRAMES` frames are decoded without skipping and held back until each
        has come out at the place of its pts: where the decoder's pts are out of order (OpenCV's
        Megamind.avi, DivX packed B-frames: 1, 2, 3, 5, 4, ...), the rank of a pts is not the frame's place,
        the timestamps are dropped and -1 is returned (the caller then scans and counts every frame).

        Frames skipped on purpose count as decoded. Returns None when done, or the last index yielded
        once a decoded frame carries a pts no packet has (the caller then scans every frame).
        """
        position = {pts: index for index, pts in enumerate(self._timestamps)}
        convert = self._pictures(grey_size)
        last, yielded = -1, -1  # the highest index decoded or skipped on purpose, and yielded
        held: list[tuple[int, av.VideoFrame]] | None = []  # sampled frames of the checked start; None once checked
        decoded = 0

        def skippable(packet: av.Packet) -> bool:
            nonlocal last
            index = position.get(packet.pts) if packet.size else None
            if held is not None or index is None or index % interval == 0 or packet.is_keyframe:
                return False
            last = max(last, index)
            return True

        with self._open() as container:
            for frame in self._decode(container, skippable):
                index = position.get(frame.pts)
                if index is None:
                    return yielded
                last = max(last, index)
                if held is not None:
                    if index != decoded:
                        self._timestamps = [None] * len(self._timestamps)
                        return -1
                    decoded += 1
                    if index % interval == 0:
                        held.append((index, frame))
                    if decoded < _CHECKED_FRAMES:
                        continue
                    frames, held = held, None
                    for index, frame in frames:
                        yield index, *convert(frame)
                        yielded = index
                elif index % interval == 0:
                    yield index, *convert(frame)
                    yielded = index
        for index, frame in held or ():  # a file of fewer frames than are checked
            yield index, *convert(frame)
        self._set_count(last + 1)
        return None

    def _timestamps_identify_frames(self) -> bool:
        """Whether every frame has a pts of its own whose place is known (demuxing the file first when no
        scan came before): not for pts that are decode timestamps until a scan has decoded every frame."""
        if self._timestamps is None:
            self._index_packets()
        timestamps = self._timestamps
        return None not in timestamps and len(set(timestamps)) == len(timestamps)

    def _seekable(self) -> bool:
        """Whether frames can be found by seeking to pts."""
        return self._timestamps_identify_frames() and self._seeks_land

    def _keyframe_before(self) -> list[int]:
        """For every frame, the index of the keyframe that decoding it starts from."""
        last_key, before = 0, []
        for index, is_key in enumerate(self._keyframes):
            last_key = index if is_key else last_key
            before.append(last_key)
        return before

    def _groups(self, indices: list[int], workers: int) -> list[list[int]]:
        """Whole GOPs per group, balanced by the frames each group decodes (longest first, to the lightest)."""
        if workers < 2 or not self._seekable():
            return [indices]
        keyframe_before = self._keyframe_before()
        runs: dict[int, list[int]] = {}
        for index in indices:
            if index < len(keyframe_before):
                runs.setdefault(keyframe_before[index], []).append(index)
        if len(runs) < 2:
            return [indices]
        groups: list[list[int]] = [[] for _ in range(min(workers, len(runs)))]
        loads = [0] * len(groups)
        for start, run in sorted(runs.items(), key=lambda item: item[0] - item[1][-1]):
            lightest = loads.index(min(loads))
            groups[lightest].extend(run)
            loads[lightest] += run[-1] - start + 1
        late = [index for index in indices if index >= len(keyframe_before)]  # past the end: left out by _read
        return [sorted(group + (late if number == 0 else [])) for number, group in enumerate(groups)]

    def _read(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        if not self._seekable():
            return self._read_sequentially(indices, concurrent)
        timestamps = self._timestamps
        position = {pts: index for index, pts in enumerate(timestamps)}
        keyframe_before = self._keyframe_before()
        found: dict[int, Tensor] = {}
        reformatter = VideoReformatter()
        with self._open(one_thread=concurrent) as container:
            stream = container.streams.video[0]
            decoded, current = None, -1  # frame iterator and index of the frame it produced last
            for target in indices:
                if target >= len(timestamps):
                    break
                # Decoding on is cheaper than seeking unless a keyframe lies between here and the target.
                if decoded is None or target <= current or keyframe_before[target] > current:
                    # Seek to the keyframe's own pts: containers index keyframes by dts, and with B-frames a
                    # frame's pts can pass the dts of the next keyframe, which would then skip the frame.
                    container.seek(timestamps[keyframe_before[target]], backward=True, stream=stream)
                    decoded, current = self._decode(container), -1
                    first = next(decoded, None)
                    if first is None or position.get(first.pts, target + 1) > keyframe_before[target]:
                        # the seek passed its keyframe (inexact in MPEG-TS): only decoding from the start is sure
                        self._seeks_land = False
                        return self._read_sequentially(indices, concurrent)
                    decoded = itertools.chain((first,), decoded)
                for frame in decoded:
                    place = position.get(frame.pts)
                    if current >= 0 and place != current + 1:
                        # each frame after a seek's first is the next one shown; where it is not, the ranks of
                        # the pts are not the frames' places (Megamind.avi): only counting from the start is sure
                        self._timestamps = [None] * len(timestamps)
                        return self._read_sequentially(indices, concurrent)
                    current = place
                    if current >= target:
                        break
                if current == target:
                    found[target] = self._rgb(frame, reformatter)
        return found

    def _read_sequentially(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        """Decode from the start up to the last index: for streams whose frames carry no usable pts."""
        wanted, found, reformatter = set(indices), {}, VideoReformatter()
        with self._open(one_thread=concurrent) as container:
            for index, frame in enumerate(self._decode(container)):
                if index in wanted:
                    found[index] = self._rgb(frame, reformatter)
                if index >= indices[-1]:
                    break
        return found

    def _index_packets(self) -> None:
        """Frame timestamps and keyframe flags from the packets, without decoding.

        Sorting the pts puts the frames in presentation order, unless the pts are decode timestamps on a
        stream whose decoder reorders frames (:func:`_pts_in_decode_order`): then the timestamps are left
        unknown (None), which makes scans decode and count every frame, and reads decode from the start.
        """
        with self._open() as container:
            reorders = container.streams.video[0].codec_context.has_b_frames
            packets = [(packet.pts, bool(packet.is_keyframe)) for packet in _demux(container)
                       if packet.size and not packet.is_discard]
        timestamps = [pts for pts, _ in packets]
        if _pts_in_decode_order(reorders, timestamps) and self._output_pts_decrease():
            timestamps, self._pts_are_decode_order = [None] * len(packets), True
        elif None not in timestamps:
            packets.sort()  # decode order to presentation order
            timestamps = [pts for pts, _ in packets]
        self._timestamps = timestamps
        self._keyframes = [is_key for _, is_key in packets]

    def _output_pts_decrease(self) -> bool:
        """Whether the pts of the first :data:`_CHECKED_FRAMES` frames the decoder gives decrease somewhere."""
        with self._open(one_thread=True) as container:
            return _pts_decrease(itertools.islice(self._decode(container), _CHECKED_FRAMES))


class _DecordVideo(VideoSource):
    """A file decoded with decord."""

    def __init__(self, path: str) -> None:
        try:
            import decord
        except ImportError as error:
            raise VideoReadError(f"{path}: reader='decord' needs the decord package ({error})") from error
        self._path = path
        self._library = decord
        self._reader = None
        reader = self._open()
        try:
            first = reader.next().asnumpy()
        except (StopIteration, decord.DECORDError) as error:
            raise VideoReadError(f"{path}: no video frame could be decoded") from error
        fps = reader.get_avg_fps()
        super().__init__(VideoInfo(float(fps), len(reader), first.shape[0], first.shape[1], os.path.basename(path)))

    def _open(self):
        """The decord VideoReader, opened on first use."""
        if self._reader is None:
            try:
                self._reader = self._library.VideoReader(self._path, ctx=self._library.cpu(0))
            except (RuntimeError, self._library.DECORDError) as error:
                raise VideoReadError(f"{self._path}: cannot be read by decord ({_first_line(error)})") from error
        return self._reader

    def _scan(self, interval: int, grey_size: tuple[int, int] | None) -> Iterator[tuple[int, Tensor, None]]:
        reader = self._open()
        reader.seek(0)
        count = 0
        # next() on every frame, not get_batch: get_batch can loop forever on indices that do not exist.
        for index in range(self._info.num_frames):
            try:
                frame = reader.next()
            except StopIteration:
                break
            except self._library.DECORDError as error:
                warnings.warn(f"{self._path}: decoding stopped early ({_first_line(error)})", stacklevel=3)
                break
            _beat()
            count = index + 1
            if index % interval == 0:
                yield index, torch.from_numpy(frame.asnumpy()).permute(2, 0, 1), None
        self._set_count(count)

    def _read(self, indices: list[int], concurrent: bool = False) -> dict[int, Tensor]:
        reader = self._open()
        found = {}
        for index in indices:
            try:
                found[index] = torch.from_numpy(reader[index].asnumpy()).permute(2, 0, 1)
            except self._library.DECORDError:
                break
            _beat()
        return found

    def close(self) -> None:
        self._reader = None


def _packed_rgb(frame: av.VideoFrame, height: int, width: int, reformatter: VideoReformatter) -> Tensor:
    """uint8 ``(3, height, width)`` through FFmpeg's packed RGB: a channels-last view, transposed when stacked."""
    packed = reformatter.reformat(frame, format="rgb24", width=width, height=height)
    return torch.from_numpy(packed.to_ndarray()).permute(2, 0, 1)


def _planar_rgb(frame: av.VideoFrame, reformatter: VideoReformatter) -> Tensor:
    """uint8 ``(3, H, W)`` through FFmpeg's planar RGB (``gbrp``), whose planes are copied as they are."""
    planar = reformatter.reformat(frame, format="gbrp")
    rgb = torch.empty(3, frame.height, frame.width, dtype=torch.uint8)
    for channel, plane in zip((1, 2, 0), planar.planes):  # gbrp stores green, blue, red
        rows = torch.frombuffer(plane, dtype=torch.uint8).view(plane.height, plane.line_size)
        rgb[channel].copy_(rows[:, : frame.width])
    return rgb


def _decoder_grey(frame: av.VideoFrame, size: tuple[int, int], reformatter: VideoReformatter) -> Tensor:
    """float ``(1, h, w)`` in [0, 1]: FFmpeg's 16-bit grey of ``frame``, scaled bilinearly to ``size``.

    Its luma plane, expanded to full range; 16 bits keep the fractions of the resampled grey levels,
    which rounding to 8 bits would cost the keypoints' precision.
    """
    height, width = size
    plane = reformatter.reformat(frame, format=_GREY16, width=width, height=height, interpolation="BILINEAR").planes[0]
    rows = torch.frombuffer(plane, dtype=torch.uint16).view(plane.height, plane.line_size // 2)
    return rows[:, :width].float().mul_(1.0 / 65535.0).unsqueeze(0)


def _grey_is_faithful(grey: Tensor, rgb: Tensor) -> bool:
    """Whether the decoder's ``grey`` (1, h, w) is :func:`~seetrek_torch.grey.grey_frames` of ``rgb``
    (3, H, W) up to rounding: within 0.01 on average and 0.02 in every row and column (a lost column
    or a misread range shows). Here they differ by 0.005 on average, FFmpeg's luma being ~1 grey level
    brighter than the luma of its RGB, which no feature sees."""
    difference = (grey - grey_frames(rgb[None], tuple(grey.shape[-2:]))[0]).abs_()[0]
    return bool(difference.mean() <= 0.01 and difference.mean(0).max() <= 0.02 and difference.mean(1).max() <= 0.02)


def _stacked(chunk: list[tuple[int, Tensor, Tensor | None]],
             grey_size: tuple[int, int] | None) -> tuple[Tensor, Tensor, Tensor | None]:
    """(indices, frames, grey) of a chunk of scanned pictures; grey the decoder did not make is made here."""
    indices, frames, greys = zip(*chunk)
    rgb = torch.stack(frames)
    if grey_size is None:
        return torch.tensor(indices), rgb, None
    grey = [g if g is not None else grey_frames(f[None], grey_size)[0] for f, g in zip(frames, greys)]
    return torch.tensor(indices), rgb, torch.stack(grey)


def _colour_kind(frame: av.VideoFrame) -> tuple:
    """What FFmpeg's conversion of ``frame`` to RGB depends on besides its size: format and colour tags."""
    return frame.format.name, frame.colorspace, frame.color_range


def _planar_conversion_is_exact(frame: av.VideoFrame) -> bool:
    """Whether FFmpeg converts frames of this format, size and colour tags to planar RGB exactly as to
    packed RGB, tried on one frame of random pixels.

    The planar path saves the (3, H, W) transposition of packed pixels, ~0.7 ms per 640x480 frame and
    ~11 ms per 1920x1440 one here, but is not exact everywhere: yuv420p frames whose width lies 2-8 past a
    multiple of 16 lose their last columns (FFmpeg 7 in PyAV 18), and formats deeper than 8 bits are
    dithered apart at some sizes (odd-sized 10-bit 4:2:0), which random bytes, mostly out of their range,
    would not show: those always take the packed path.
    """
    if any(component.bits > 8 for component in frame.format.components):
        return False
    try:
        probe = av.VideoFrame(frame.width, frame.height, frame.format.name)
        probe.colorspace, probe.color_range = frame.colorspace, frame.color_range
        noise = np.random.default_rng(0)
        for plane in probe.planes:
            plane.update(noise.integers(0, 256, plane.buffer_size, dtype=np.uint8).tobytes())
        packed = _packed_rgb(probe, frame.height, frame.width, VideoReformatter())
        return torch.equal(packed, _planar_rgb(probe, VideoReformatter()))
    except (av.FFmpegError, ValueError, TypeError):  # formats FFmpeg cannot allocate or convert to planes
        return False


def _demux(container: av.container.InputContainer) -> Iterator[av.Packet]:
    """The packets of the first video stream, each one a sign of progress for the watchdog."""
    for packet in container.demux(container.streams.video[0]):
        _beat()
        yield packet


_CHECKED_FRAMES = 16  # frames decoded to see whether their pts come out in order


def _pts_decrease(frames: Iterable[av.VideoFrame]) -> bool:
    """Whether the pts of decoded ``frames`` (those that have one) decrease somewhere."""
    previous = None
    for frame in frames:
        if frame.pts is not None:
            if previous is not None and frame.pts < previous:
                return True
            previous = frame.pts
    return False


def _pts_in_decode_order(reorders: bool, timestamps: Iterable[int | None]) -> bool:
    """Whether packets' pts (in decode order) may be decode timestamps on a stream whose decoder reorders frames.

    With B-frames (FFmpeg's ``has_b_frames``, which it learns from the stream's parameters or guesses from
    its first frames on opening), frames are shown in another order than they are decoded, so true pts
    decrease somewhere in decode order, within the first group of pictures; pts that never do (all known)
    cannot be the order frames are shown in, but that of their decoding: a muxer bug that real files have
    (OpenCV's box.mp4: FFmpeg shows its frames with the pts 0, 101000, 67000, 134000, 34000, ...). Stops at
    the first decrease. A stream that may reorder but used no B-frames (x264 with ``bf`` > 0 that chose
    none: I, P, P, ...) has such pts too, but rightly: callers confirm by decoding the first frames
    (:func:`_pts_decrease` of the decoder's output, which stays in order there).
    """
    if not reorders:
        return False
    previous, seen = None, False
    for pts in timestamps:
        if pts is None or (previous is not None and pts < previous):
            return False
        previous, seen = pts, True
    return seen


def _count_from_duration(container: av.container.InputContainer, stream: av.video.VideoStream, fps: float) -> int:
    """Frame count estimated from the stated duration (0 if none), for containers like MKV that state no count."""
    if stream.duration is not None and stream.time_base is not None:
        seconds = float(stream.duration * stream.time_base)
    elif container.duration is not None:
        seconds = container.duration / av.time_base
    else:
        return 0
    return max(round(seconds * fps), 0)


def _index_list(indices: Sequence[int] | Tensor, info: VideoInfo) -> list[int]:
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


def _first_line(error: Exception) -> str:
    """The first line of an error message (decord's carry a stack trace)."""
    return str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__


def decode_timeout() -> float | None:
    """Seconds a decoder may go without a frame before it is abandoned; None when the watchdog is off.

    ``$SEETREK_DECODE_TIMEOUT`` (read on every open, scan and read, so DataLoader and batch workers
    inherit it) overrides the default of 60 s; ``0`` turns the watchdog off.
    """
    text = os.environ.get(DECODE_TIMEOUT_ENV, "").strip()
    try:
        seconds = float(text) if text else _DEFAULT_DECODE_TIMEOUT
    except ValueError as error:
        raise InputError(f"${DECODE_TIMEOUT_ENV} must be a number of seconds, got {text!r}") from error
    if not seconds >= 0:
        raise InputError(f"${DECODE_TIMEOUT_ENV} must be >= 0, got {text!r}")
    return seconds or None


_ABANDONED: list[threading.Thread] = []
_ABANDONED_LOCK = threading.Lock()


def stalled_decoders() -> int:
    """Decoder threads of this process that were abandoned and are still running.

    Python cannot stop a thread, so a decoder stuck in native code keeps its core; a worker process
    that sees a non-zero count can retire and be replaced.
    """
    with _ABANDONED_LOCK:
        _ABANDONED[:] = [thread for thread in _ABANDONED if thread.is_alive()]
        return len(_ABANDONED)


_ITEM, _END, _ERROR = "item", "end", "error"


class _DecodeThread(threading.Thread):
    """Runs one decoding job, handing its items over one at a time and noting the time of each step."""

    def __init__(self, job: Callable[[], Iterator], name: str) -> None:
        super().__init__(name=f"seetrek-decode {name}", daemon=True)
        self.job = job
        self.handoff: queue.Queue = queue.Queue(maxsize=1)  # one item in flight keeps memory as before
        self.stop = threading.Event()
        self.last_progress = time.monotonic()

    def run(self) -> None:
        items = None
        try:
            items = self.job()
            for item in items:
                if not self._hand_over(_ITEM, item):
                    return
            self._hand_over(_END, None)
        except BaseException as error:  # re-raised in the consumer's thread
            self._hand_over(_ERROR, error)
        finally:
            if hasattr(items, "close"):
                items.close()

    def _hand_over(self, kind: str, value) -> bool:
        """Queue ``(kind, value)``; False when the consumer has gone."""
        while not self.stop.is_set():
            try:
                self.handoff.put((kind, value), timeout=0.1)
            except queue.Full:
                continue
            self.last_progress = time.monotonic()  # the consumer may have kept it waiting
            return True
        return False


def _beat() -> None:
    """Record progress of the decoding job running on this thread, if it is watched."""
    thread = threading.current_thread()
    if isinstance(thread, _DecodeThread):
        thread.last_progress = time.monotonic()


def _watched(job: Callable[[], Iterator[_T]], name: str, on_stall: Callable[[], None] | None = None) -> Iterator[_T]:
    """The items of ``job()``, produced on a :class:`_DecodeThread` that is abandoned when it stalls.

    Raises:
        VideoReadError: no progress for :func:`decode_timeout` seconds (after ``on_stall()``).
    """
    timeout = decode_timeout()
    if timeout is None:
        yield from job()
        return
    thread = _DecodeThread(job, name)
    thread.start()
    try:
        while True:
            waited = time.monotonic() - thread.last_progress
            try:
                kind, value = thread.handoff.get(timeout=max(timeout - waited, 0.01))
            except queue.Empty:
                if time.monotonic() - thread.last_progress < timeout:
                    continue
                with _ABANDONED_LOCK:
                    _ABANDONED.append(thread)
                if on_stall is not None:
                    on_stall()
                raise VideoReadError(f"{name}: the decoder made no progress for {timeout:g} s and was "
                                     f"abandoned (${DECODE_TIMEOUT_ENV} sets the limit)") from None
            if kind == _ERROR:
                raise value
            if kind == _END:
                return
            yield value
    finally:
        thread.stop.set()


def _first(items: Iterator[_T]) -> _T:
    """The first item of a watched job, closing it."""
    with closing(items) as iterator:
        return next(iterator)
