"""Packets and their timestamps: demuxing under the watchdog, and whether pts can tell frames apart.

Where a stream with B-frames carries its decode timestamps as pts (a muxer bug of real files, OpenCV's
sample ``box.mp4`` among them: pts that never decrease in decode order on a stream whose decoder reorders
frames), the rank of a pts is not the frame's place. Such a stream is confirmed where the decoder's first
:data:`CHECKED_FRAMES` frames come out with pts out of order; x264 streams that allow B-frames but used none
keep the fast paths.
"""

from __future__ import annotations

from typing import Iterable, Iterator

import av

from .watchdog import beat


def demux(container: av.container.InputContainer, stream: av.VideoStream) -> Iterator[av.Packet]:
    """The packets of ``stream``, each one a sign of progress for the watchdog."""
    for packet in container.demux(stream):
        beat()
        yield packet


def never_shown(pts: int | None, first_shown: int | None) -> bool:
    """Whether a packet's frame comes before ``first_shown``, the pts of the first frame the decoder gives.

    A decoder gives frames in the order shown, so such a frame is one it dropped: a stream cut between
    keyframes (an MPEG-TS recording that starts inside a group of pictures) begins with frames whose
    references are missing.
    """
    return pts is not None and first_shown is not None and pts < first_shown


CHECKED_FRAMES = 16  # frames decoded to see whether their pts come out in order


def pts_decrease(frames: Iterable[av.VideoFrame]) -> bool:
    """Whether the pts of decoded ``frames`` (those that have one) decrease somewhere."""
    previous = None
    for frame in frames:
        if frame.pts is not None:
            if previous is not None and frame.pts < previous:
                return True
            previous = frame.pts
    return False


def pts_in_decode_order(reorders: bool, timestamps: Iterable[int | None]) -> bool:
    """Whether packets' pts (in decode order) may be decode timestamps on a stream whose decoder reorders frames.

    With B-frames (FFmpeg's ``has_b_frames``, which it learns from the stream's parameters or guesses from
    its first frames on opening), frames are shown in another order than they are decoded, so true pts
    decrease somewhere in decode order, within the first group of pictures; pts that never do (all known)
    cannot be the order frames are shown in, but that of their decoding: a muxer bug that real files have
    (OpenCV's box.mp4: FFmpeg shows its frames with the pts 0, 101000, 67000, 134000, 34000, ...). Stops at
    the first decrease. A stream that may reorder but used no B-frames (x264 with ``bf`` > 0 that chose
    none: I, P, P, ...) has such pts too, but rightly: callers confirm by decoding the first frames
    (:func:`pts_decrease` of the decoder's output, which stays in order there).
    """
    if not reorders:
        return False
    previous, seen = None, False
    for pts in timestamps:
        if pts is None or (previous is not None and pts < previous):
            return False
        previous, seen = pts, True
    return seen
