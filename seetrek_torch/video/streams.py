"""The video stream of a file that players show, where a file holds more than one.

Music files and some videos carry a still picture as a video stream of its own: cover art (FFmpeg's
``attached_pic`` disposition: ID3 and mp4 ``covr`` pictures), or a one-frame track beside the video in
Matroska or mp4. FFmpeg's ``av_find_best_stream`` ranks the default flag above the frame count, and mp4's
muxer flags the first video track default, so a one-frame track ahead of the video can be its best
stream. Cover art is never the video, and of several other video streams a one-frame one is read only
where no stream has more: a file of cover art alone has no video to read. Telling them apart costs a file
of several video streams a demux of the whole file, once (28 ms for 3,600 packets).
"""

from __future__ import annotations

from collections import Counter

import av

from ..errors import VideoReadError
from .watchdog import beat

__all__ = ["shown_stream", "video_streams"]


def video_streams(container: av.container.InputContainer) -> list[av.VideoStream]:
    """The file's video streams that are not cover art."""
    return [stream for stream in container.streams.video if not _is_cover_art(stream)]


def shown_stream(container: av.container.InputContainer) -> av.VideoStream:
    """The video stream players show: of :func:`video_streams`, the only one, or, of several, FFmpeg's
    best if it has more than one packet, else the one of the most packets (counted to the end of the
    file, or to its first damaged packet, on a container of its own).

    Raises:
        VideoReadError: the file has no video stream, or only cover art.
    """
    candidates = video_streams(container)
    if not candidates:
        what = "only cover art (a still picture)" if container.streams.video else "no video stream"
        raise VideoReadError(f"{container.name}: the file has {what}")
    if len(candidates) == 1:
        return candidates[0]
    counts = _packet_counts(container.name, [stream.index for stream in candidates])
    best = container.streams.best("video")
    if best in candidates and counts[best.index] > 1:
        return best
    return max(candidates, key=lambda stream: counts[stream.index])


def _packet_counts(path: str, indices: list[int]) -> Counter:
    """Packets of each of the streams ``indices``, up to the end of the file or its first damaged packet."""
    counts: Counter = Counter()
    with av.open(path) as container:
        try:
            for packet in container.demux([container.streams[index] for index in indices]):
                beat()
                if packet.size:
                    counts[packet.stream.index] += 1
        except av.FFmpegError:  # a truncated or damaged file: the packets before the damage count
            pass
    return counts


def _is_cover_art(stream: av.VideoStream) -> bool:
    return bool(stream.disposition & av.stream.Disposition.attached_pic)
