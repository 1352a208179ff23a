"""Files decoded with decord, the reader of MLLM tooling, and the files it gets wrong, read with PyAV.

decord trusts the container's frame count and loops forever in native code on a frame past the real end
(dmlc/decord#373) until a scan has measured the count. It ignores the display matrix and the sample aspect
ratio, so files not shown as stored are read with PyAV (a file decord reads right costs one PyAV frame
decode more to open). Its reads by index land on neighbouring frames of streams with B-frames that carry
decode timestamps as pts, so those are read with PyAV too (which costs a file with B-frames demuxing a
packet or two more to open, and one whose pts look like decode timestamps decoding its first 16 frames).
decord's reads land a frame off on ``Megamind.avi`` too, which is not looked for. An mp4 cut without
re-encoding keeps the frames before the cut, which its edit list discards: decord counts them and, past the
frames shown, returns neighbours "recovered" in their place, so such files are read with PyAV too. decord
gives HDR frames (HLG, PQ) as they are stored; PyAV's reader tone-maps them to SDR as players do
(:mod:`~.tone_mapping`), so they are read with PyAV too, and so are files of several video streams (decord
may read a still among them, :mod:`~.streams`), MPEG-TS files (decord skips their first group of
pictures) and streams cut between keyframes (decord counts the frames the decoder drops).
"""

from __future__ import annotations

import itertools
import os
import warnings
from typing import Iterator

import av
import torch
from torch import Tensor

from ..errors import VideoReadError
from .orientation import display_of
from .packets import CHECKED_FRAMES, demux, never_shown, pts_decrease, pts_in_decode_order
from .pyav_reader import PyAVVideo
from .source import VideoInfo, VideoSource
from .streams import shown_stream, video_streams
from .tone_mapping import is_hdr
from .watchdog import beat


def decord_unless_turned(path: str, threads: int | None) -> VideoSource:
    """decord's reader, or PyAV's for a file decord gets wrong (0.6, :func:`_decord_misreads`)."""
    return PyAVVideo(path, threads) if _decord_misreads(path) else DecordVideo(path)


def _decord_misreads(path: str) -> bool:
    """Whether decord reads the file's frames wrongly, or other frames than players show.

    A file of several video streams besides cover art: decord's own FFmpeg (4.1) chooses among them by
    rules of its own, which can pick a one-frame still (:mod:`~.streams`).

    MPEG-TS: decord skips the first group of pictures of a transport stream, cut or not, and repeats the
    last frame in its place (an H.264 or MPEG-2 TS of 48 frames in groups of 12 gives frames 11, 12, ...,
    47, 47, ...), and its reads land as far off.

    A file not shown as stored: decord ignores the sample aspect ratio and mirrors (a left-right mirror
    comes out turned by a half turn instead), and gives frames of a quarter turn four channels of scrambled
    pixels. Asking PyAV costs opening the file and decoding one frame (~20 ms at 640x480).

    A stream with B-frames whose pts are its decode timestamps (:func:`pts_in_decode_order`): decord's
    scans decode in order, but its reads by index seek by pts and land a frame or two off (frame 37 of
    OpenCV's box.mp4 is its frame 35). Asking PyAV costs, for a stream with B-frames, demuxing on past the
    first frame up to the first pts lower than one before it (the next packet or two; every packet of such
    a file, and then decoding its first frames to see their pts come out of order: a stream that may
    reorder but used no B-frame keeps decord).

    A cut file: packets its edit list discards come before the first frame shown, which is decoded anyway.

    A stream cut between keyframes: the frames the decoder drops (:func:`~.packets.never_shown`), which
    decord counts all the same, are packets before the first frame decoded.

    An HDR file: its first frame's transfer tag.

    A file that PyAV cannot demux or decode is left to decord, which reports what it makes of it.
    """
    try:
        with av.open(path) as container:
            if container.format.name == "mpegts" or len(video_streams(container)) > 1:
                return True
            stream = shown_stream(container)  # the only one; cover art alone raises
            stream.thread_count = 1
            packets, timestamps, first = demux(container, stream), [], None
            for packet in packets:  # container.decode(stream), noting the pts of the frames' packets
                if packet.is_discard:
                    return True
                if packet.size:
                    timestamps.append(packet.pts)
                frames = packet.decode()
                if frames:
                    first = frames[0]
                    break
            if first is None:
                return False
            if not display_of(first, stream, path).is_plain or is_hdr(first.color_trc):
                return True
            if any(never_shown(pts, first.pts) for pts in timestamps):
                return True
            later = (packet.pts for packet in packets if packet.size and not packet.is_discard)
            if not pts_in_decode_order(stream.codec_context.has_b_frames, itertools.chain(timestamps, later)):
                return False
        # confirmed where the decoder's output reorders them (not where no B-frame was used)
        with av.open(path) as container:
            stream = shown_stream(container)
            stream.thread_count = 1
            return pts_decrease(itertools.islice(container.decode(stream), CHECKED_FRAMES))
    except (av.FFmpegError, UnicodeDecodeError):
        return False


class DecordVideo(VideoSource):
    """A file decoded with decord."""

    def __init__(self, path: str) -> None:
        try:
            import decord
        except ImportError as error:
            raise VideoReadError(f"{path}: reader='decord' needs the decord package ({error})") from error
        self._path = path
        self._library = decord
        self._reader = None
        self._timing: PyAVVideo | None = None  # opened for the frames' timestamps, on first use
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
                raise VideoReadError(f"{self._path}: cannot be read by decord ({_first_line(error)}); "
                                     f"reader='auto' reads files with PyAV") from error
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
            beat()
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
            beat()
        return found

    def _times(self) -> Tensor | None:
        """The timestamps PyAV reads, one reading of them for both readers (decord's own table would also hold
        the packets an edit list discards, though such files are read with PyAV); decord's frame i is the
        i-th shown, as PyAV's is."""
        if self._timing is None:
            self._timing = PyAVVideo(self._path, threads=1)
        return self._timing._times()

    def close(self) -> None:
        self._reader = None


def _first_line(error: Exception) -> str:
    """The first line of an error message (decord's carry a stack trace)."""
    return str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
