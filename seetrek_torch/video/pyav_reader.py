"""Files decoded with PyAV (FFmpeg): streaming scans with frame skipping, parallel reads by index.

Reads by index decode their groups of pictures (GOPs) in parallel, one decoder per torch thread. Where a
seek lands past the keyframe asked for (MPEG-TS seeks by byte position), reads decode from the start
instead. Where every frame has a pts of its own, scans let FFmpeg skip the frames that are neither
sampled nor referenced by others (2-minute walk at N = 4: 2,511 of 3,600 frames decoded, 5.6 against
6.7 CPU-s).

Where pts are decode timestamps (:func:`~.packets.pts_in_decode_order`), the first scan of such a file
decodes every frame and counts them in the decoder's output order, the order players show, reads before it
decode from the start, and later scans and reads know each frame by the pts it carried in that scan. So
too where the decoder gives pts out of order on packets whose pts look right (OpenCV's ``Megamind.avi``,
DivX packed B-frames: 1, 2, 3, 5, 4, ...), found by the first scan, whose first 16 frames are decoded
without skipping and checked, or by a read, whose frames must come out at consecutive places; there the
packets' pts may not be those of the frames they label (Megamind's are not), so later scans decode every
frame too.

Frames come out as players show them, once, at decoding (:mod:`~seetrek_torch.video.orientation`): the
display matrix's quarter turns and mirrors (a phone video stored 384x288 and shown upright comes out 288
wide and 384 tall), and the sample aspect ratio, stretched to square pixels (4:3 pixels stored 288x288 come
out 384x288): :class:`~.source.VideoInfo`'s size, the RGB of scans and reads, and the grey of scans for
odometry. Scans for odometry take each frame's grey from FFmpeg's luma plane, scaled in C (stretched from
the stored luma in FFmpeg's one resampling to the unturned grey size, then turned like the RGB), instead of
from its RGB in torch. Turns are tensor transposes and flips, not resampling; frames of files shown as
stored take the same path as ever. HDR frames (HLG or PQ transfer) come out tone-mapped to SDR BT.709 from
FFmpeg's 16-bit RGB (:mod:`~seetrek_torch.video.tone_mapping`), and their grey for odometry is taken from
that RGB in torch.
"""

from __future__ import annotations

import itertools
import os
import sys
import warnings
from typing import Callable, Iterator

import av
from av.video.reformatter import VideoReformatter
import numpy as np
import torch
from torch import Tensor

from ..errors import VideoReadError
from .grey import grey_frames
from .orientation import display_of
from .packets import CHECKED_FRAMES, demux, never_shown, pts_decrease, pts_in_decode_order
from .source import VideoInfo, VideoSource
from .streams import shown_stream
from .tone_mapping import content_peak_nits, tone_map_of
from .watchdog import beat


_GREY16 = "gray16le" if sys.byteorder == "little" else "gray16be"  # read back as native uint16
_GBRP16 = "gbrp16le" if sys.byteorder == "little" else "gbrp16be"
_UNSPECIFIED_MATRIX = 2  # FFmpeg's AVColorSpace code of a frame's unspecified matrix
_BT2020_MATRIX = 9  # swscale's SWS_CS_BT2020, the code PyAV's reformat takes for BT.2020's non-constant luminance


class PyAVVideo(VideoSource):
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
        self._stream_index: int | None = None  # of the stream players show, chosen on the first open
        with self._open() as container:
            stream = self._stream(container)
            rate = stream.average_rate or stream.guessed_rate or stream.base_rate
            if not rate:
                raise VideoReadError(f"{path}: the video stream has no frame rate")
            first = next(self._decode(container), None)
            if first is None:
                raise VideoReadError(f"{path}: no video frame could be decoded")
            display = display_of(first, stream, path)
            self._time_base = float(stream.time_base) if stream.time_base else None
        # Frames are converted at their stretched size, then turned by _display (None: shown as stored).
        self._stored_size = (first.height, first.width)
        self._stretched_size = display.stretched_size(first.height, first.width)
        self._display = None if display.is_plain else display
        # HDR frames are tone-mapped to SDR (None: SDR, converted by FFmpeg alone)
        self._tone_map = tone_map_of(first.color_trc, first.color_primaries, path, content_peak_nits(first))
        # frames of the stream's own format, size and colour tags convert straight to planes when that is exact
        exact = self._tone_map is None and _planar_conversion_is_exact(first)
        self._planar_kind = _colour_kind(first) if exact else None
        self._grey_faithful: dict[tuple, bool] = {}  # by format, colour tags and grey size, see _grey
        name = os.path.basename(path)
        height, width = display.shown_size(*self._stored_size)
        # The frames are counted by their packets (the demux that scans and reads need anyway): a count that
        # the container states includes the packets an mp4 edit list discards (a cut of 90 frames that shows
        # 60 says 90), and one estimated from the stated duration at the declared rate is wrong at a variable
        # rate (45 frames written at 15 and then 6 a second in Matroska, declared 30: 155)
        self._index_packets(first.pts)
        super().__init__(VideoInfo(float(rate), len(self._timestamps), height, width, name))

    def _open(self, one_thread: bool = False) -> av.container.InputContainer:
        """Open the file with threaded decoding of its shown video stream (one FFmpeg thread if ``one_thread``)."""
        try:
            container = av.open(self._path)
        except (av.FFmpegError, UnicodeDecodeError) as error:
            raise VideoReadError(f"{self._path}: cannot be read as a video ({error})") from error
        if self._stream_index is None:
            try:
                self._stream_index = shown_stream(container).index
            except VideoReadError:
                container.close()
                raise
        stream = self._stream(container)
        stream.thread_type = "AUTO"
        threads = 1 if one_thread else self._threads
        if threads is not None:
            stream.thread_count = threads
        return container

    def _stream(self, container: av.container.InputContainer) -> av.VideoStream:
        """The stream players show, in ``container`` (one of this file's)."""
        return container.streams[self._stream_index]

    def _decode(self, container: av.container.InputContainer,
                skippable: Callable[[av.Packet], bool] | None = None) -> Iterator[av.VideoFrame]:
        """Decoded frames until the end, or until the first damaged packet of a truncated or corrupt file.

        ``skippable(packet)``: whether the decoder may skip the packet's frame if no other frame
        references it (FFmpeg's ``skip_frame``, set packet by packet).
        """
        stream = self._stream(container)
        try:
            if skippable is None:
                frames = container.decode(stream)
            else:
                frames = self._decode_packets(demux(container, stream), stream.codec_context, skippable)
            for frame in frames:
                beat()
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
        an anamorphic one stretched, in FFmpeg's scaler; an HDR one tone-mapped from its 16-bit RGB."""
        height, width = self._stretched_size
        if self._tone_map is not None:
            rgb = self._tone_map(_rgb48(frame, height, width, reformatter))
        elif (frame.height, frame.width) == (height, width) and _colour_kind(frame) == self._planar_kind:
            rgb = _planar_rgb(frame, reformatter)
        else:
            rgb = _packed_rgb(frame, height, width, reformatter)
        return rgb if self._display is None else self._display.turn(rgb)

    def _grey(self, frame: av.VideoFrame, rgb: Tensor, size: tuple[int, int] | None,
              reformatter: VideoReformatter) -> Tensor | None:
        """FFmpeg's grey of ``frame`` at ``size``, float ``(1, h, w)`` as shown (stretched from the stored frame
        in the one resampling, then turned); None for a frame of another size, or when the first frame of its
        format and colour tags had a grey unfaithful to its RGB ``rgb``, or for HDR frames (FFmpeg's luma is
        the HDR signal's, not the tone-mapped frame's)."""
        if size is None or self._tone_map is not None or (frame.height, frame.width) != self._stored_size:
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

        The first :data:`CHECKED_FRAMES` frames are decoded without skipping and held back until each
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
                    if decoded < CHECKED_FRAMES:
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
        """Whether every frame has a pts of its own whose place is known: not for pts that are decode
        timestamps until a scan has decoded every frame."""
        timestamps = self._timestamps
        return None not in timestamps and len(set(timestamps)) == len(timestamps)

    def _times(self) -> Tensor | None:
        """``(N,)`` the frames' pts in seconds from the first one's, where they identify the frames."""
        if self._time_base is None or self._pts_are_decode_order or not self._timestamps_identify_frames():
            return None
        timestamps = torch.tensor(self._timestamps, dtype=torch.long)
        return (timestamps - timestamps[0]).double() * self._time_base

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
            stream = self._stream(container)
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

    def _index_packets(self, first_shown: int | None) -> None:
        """Frame timestamps and keyframe flags from the packets, without decoding.

        Sorting the pts puts the frames in presentation order, unless the pts are decode timestamps on a
        stream whose decoder reorders frames (:func:`pts_in_decode_order`): then the timestamps are left
        unknown (None), which makes scans decode and count every frame, and reads decode from the start.

        Packets whose frames the decoder drops, those before ``first_shown`` (the pts of the first frame it
        gives; :func:`~.packets.never_shown`), are left out.
        """
        with self._open() as container:
            stream = self._stream(container)
            reorders = stream.codec_context.has_b_frames
            packets = [(packet.pts, bool(packet.is_keyframe)) for packet in demux(container, stream)
                       if packet.size and not packet.is_discard]
        timestamps = [pts for pts, _ in packets]
        if pts_in_decode_order(reorders, timestamps) and self._output_pts_decrease():
            timestamps, self._pts_are_decode_order = [None] * len(packets), True
        elif None not in timestamps:
            packets.sort()  # decode order to presentation order
            packets = [packet for packet in packets if not never_shown(packet[0], first_shown)]
            timestamps = [pts for pts, _ in packets]
        self._timestamps = timestamps
        self._keyframes = [is_key for _, is_key in packets]

    def _output_pts_decrease(self) -> bool:
        """Whether the pts of the first :data:`CHECKED_FRAMES` frames the decoder gives decrease somewhere."""
        with self._open(one_thread=True) as container:
            return pts_decrease(itertools.islice(self._decode(container), CHECKED_FRAMES))


def _packed_rgb(frame: av.VideoFrame, height: int, width: int, reformatter: VideoReformatter) -> Tensor:
    """uint8 ``(3, height, width)`` through FFmpeg's packed RGB: a channels-last view, transposed when stacked."""
    packed = reformatter.reformat(frame, format="rgb24", width=width, height=height)
    return torch.from_numpy(packed.to_ndarray()).permute(2, 0, 1)


def _rgb48(frame: av.VideoFrame, height: int, width: int, reformatter: VideoReformatter) -> np.ndarray:
    """uint16 ``(3, height, width)`` through FFmpeg's 16-bit planar RGB: the colour matrix and range applied, not
    the transfer. A frame of unspecified matrix takes BT.2020's (non-constant luminance, BT.2100's), not
    swscale's BT.601."""
    matrix = _BT2020_MATRIX if frame.colorspace == _UNSPECIFIED_MATRIX else None  # None: the frame's own
    planar = reformatter.reformat(frame, format=_GBRP16, width=width, height=height, src_colorspace=matrix)
    return _rgb_of_planes(planar, np.uint16)


def _planar_rgb(frame: av.VideoFrame, reformatter: VideoReformatter) -> Tensor:
    """uint8 ``(3, H, W)`` through FFmpeg's planar RGB (``gbrp``), whose planes are copied as they are."""
    return torch.from_numpy(_rgb_of_planes(reformatter.reformat(frame, format="gbrp"), np.uint8))


def _rgb_of_planes(planar: av.VideoFrame, dtype: type) -> np.ndarray:
    """``(3, H, W)`` RGB of a planar ``gbrp`` / ``gbrp16`` frame with samples of ``dtype``, its planes copied
    without their row padding."""
    rgb = np.empty((3, planar.height, planar.width), dtype=dtype)
    size = np.dtype(dtype).itemsize
    for channel, plane in zip((1, 2, 0), planar.planes):  # stored green, blue, red
        rows = np.frombuffer(plane, dtype=dtype).reshape(plane.height, plane.line_size // size)
        rgb[channel] = rows[:, : planar.width]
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
    """Whether the decoder's ``grey`` (1, h, w) is :func:`~seetrek_torch.video.grey.grey_frames` of ``rgb``
    (3, H, W) up to rounding: within 0.01 on average and 0.02 in every row and column (a lost column
    or a misread range shows). Here they differ by 0.005 on average, FFmpeg's luma being ~1 grey level
    brighter than the luma of its RGB, which no feature sees."""
    difference = (grey - grey_frames(rgb[None], tuple(grey.shape[-2:]))[0]).abs_()[0]
    return bool(difference.mean() <= 0.01 and difference.mean(0).max() <= 0.02 and difference.mean(1).max() <= 0.02)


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
