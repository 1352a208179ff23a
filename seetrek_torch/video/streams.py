"""The video stream of a file that players show, where a file holds more than one.

Music files and some videos carry a still picture as a video stream of its own: cover art (FFmpeg's
``attached_pic`` disposition: ID3 and mp4 ``covr`` pictures), or a one-frame track beside the video in
Matroska or mp4. FFmpeg's ``av_find_best_stream`` ranks the default flag above the frame count, and mp4's
muxer flags the first video track default, so a one-frame track ahead of the video can be its best
stream. Cover art is never the video, and of several other video streams a one-frame one is read only
where no stream has more: a file of cover art alone has no video to read.
"""

from __future__ import annotations

from collections import Counter

import av

from ..errors import VideoReadError

__all__ = ["shown_stream", "PROBED_PACKETS"]

PROBED_PACKETS = 64  # packets demuxed to tell a one-frame track from a video, where a file has several


def shown_stream(container: av.container.InputContainer) -> av.VideoStream:
    """The video stream players show: the only one that is not cover art, or, of several, FFmpeg's best
    among those with more than one packet in the file's first :data:`PROBED_PACKETS` (demuxed on a
    container of its own), else the one of the most.

    Raises:
        VideoReadError: the file has no video stream, or only cover art.
    """
    candidates = [stream for stream in container.streams.video if not _is_cover_art(stream)]
    if not candidates:
        what = "only cover art (a still picture)" if container.streams.video else "no video stream"
        raise VideoReadError(f"{container.name}: the file has {what}")
    if len(candidates) == 1:
        return candidates[0]
    counts = _packet_counts(container.name, [stream.index for stream in candidates])
    moving = [stream for stream in candidates if counts[stream.index] > 1]
    best = container.streams.best("video")
    if best in moving:
        return best
    return max(candidates, key=lambda stream: counts[stream.index])


def _packet_counts(path: str, indices: list[int]) -> Counter:
    """Packets of each of the streams ``indices`` among their first :data:`PROBED_PACKETS`."""
    counts: Counter = Counter()
    with av.open(path) as container:
        for packet in container.demux([container.streams[index] for index in indices]):
            if packet.size:
                counts[packet.stream.index] += 1
            if sum(counts.values()) >= PROBED_PACKETS:
                break
    return counts


def _is_cover_art(stream: av.VideoStream) -> bool:
    return bool(stream.disposition & av.stream.Disposition.attached_pic)
