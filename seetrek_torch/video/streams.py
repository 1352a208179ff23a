"""The video stream of a file that players show, where a file holds more than one.

Music files and some videos carry a still picture as a video stream of its own: cover art (FFmpeg's
``attached_pic`` disposition; ID3 and mp4 ``covr`` pictures), or a one-frame track ahead of the video in
Matroska. Players show the stream that FFmpeg's ``av_find_best_stream`` picks: the default disposition
first, then the stream of more frames, of the higher bit rate. decord picks the same one. Cover art is
never the video: a file that holds nothing else has no video to read.
"""

from __future__ import annotations

import av

from ..errors import VideoReadError

__all__ = ["shown_stream", "decords_stream"]


def shown_stream(container: av.container.InputContainer) -> av.VideoStream:
    """The video stream players show: FFmpeg's best one that is not cover art.

    Raises:
        VideoReadError: the file has no video stream, or only cover art.
    """
    moving = [stream for stream in container.streams.video if not _is_cover_art(stream)]
    if not moving:
        what = "only cover art (a still picture)" if container.streams.video else "no video stream"
        raise VideoReadError(f"{container.name}: the file has {what}")
    best = decords_stream(container)
    return best if best in moving else moving[0]


def decords_stream(container: av.container.InputContainer) -> av.VideoStream:
    """The video stream decord reads: FFmpeg's ``av_find_best_stream``, cover art included."""
    return container.streams.best("video")


def _is_cover_art(stream: av.VideoStream) -> bool:
    return bool(stream.disposition & av.stream.Disposition.attached_pic)
