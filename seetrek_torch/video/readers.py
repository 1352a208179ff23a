"""Opening a video: a file through PyAV or decord, an image sequence, or a frame tensor, as a :class:`~.source.VideoSource`.

``reader="auto"`` scans and reads with PyAV (:mod:`.pyav_reader`): the faster streaming scan of
``examples/data/room.mp4`` (600 frames at 640x480, every 4th frame, 2 cores: PyAV with threaded decoding
0.85 s, decord 1.12 s), and reads by index whose groups of pictures decode in parallel: the 8 keyframes
of a 2-minute 640x480 walk in ~0.8 s against ~1.3 s with decord, pixel for pixel the same frames.
``reader="decord"`` (the reader of MLLM tooling, :mod:`.decord_reader`) reads with PyAV the files decord
gets wrong. Image sequences (a folder of frames, or a glob pattern) are read with Pillow
(:mod:`.frame_folder`) whatever the reader; tensors are taken as shown.
"""

from __future__ import annotations

import os

from torch import Tensor

from ..errors import InputError, VideoReadError
from .decord_reader import decord_unless_turned
from .frame_folder import FrameFolderVideo
from .frame_names import is_frame_sequence
from .pyav_reader import PyAVVideo
from .source import VideoSource
from .tensor_reader import TensorVideo
from .watchdog import first_item, watched

__all__ = ["open_video", "READERS"]


READERS = ("auto", "decord", "pyav")
DEFAULT_FPS = 30.0  # of frames without times of their own: ScanNet's rate


def open_video(video: str | os.PathLike | Tensor, reader: str = "auto", fps: float | None = None,
               decoder_threads: int | None = None) -> VideoSource:
    """Open a video file, an image sequence, or wrap a frame tensor.

    Args:
        video: a path; a folder of images, one per frame, or a glob pattern naming them
            (:mod:`.frame_folder`, :mod:`.frame_names`: ScanNet's ``color/``, TUM's ``rgb/``); or a uint8 ``(T, 3, H, W)`` RGB tensor.
        reader: ``"auto"`` or ``"pyav"`` (PyAV scans and reads), or ``"decord"`` (which trusts the
            container's frame count until a scan has measured it; PyAV reads files whose frames are not
            shown as stored, which decord turns wrongly, and streams with B-frames whose pts are their decode
            timestamps, whose frames decord reads by index wrongly); ignored for a tensor and images.
        fps: frame rate of a tensor, and of the frame numbers images are named by; None: 30 (files, and images
            named by their seconds, carry their own times).
        decoder_threads: FFmpeg threads of PyAV's decoder, or threads decoding images; None: one per core.

    Raises:
        InputError: a tensor of the wrong dtype or shape, an unknown reader, or an fps that is not > 0.
        VideoReadError: a file that is missing, empty, unreadable, or holds no frames; a folder or pattern
            that cannot be listed, without images or with several kinds of them (an unreadable image, or one of
            another size than the first, raises when it is read).
    """
    if reader not in READERS:
        raise InputError(f"open_video: reader must be one of {READERS}, got {reader!r}")
    if decoder_threads is not None and not (isinstance(decoder_threads, int) and decoder_threads >= 1):
        raise InputError(f"open_video: decoder_threads must be None or an int >= 1, got {decoder_threads!r}")
    fps = DEFAULT_FPS if fps is None else fps
    if not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps < float("inf")):
        raise InputError(f"open_video: fps must be a number > 0, got {fps!r}")
    if isinstance(video, Tensor):
        return TensorVideo(video, fps)
    if not isinstance(video, (str, os.PathLike)):
        raise InputError(f"open_video: expected a path or a uint8 (T, 3, H, W) tensor, got {type(video).__name__}")
    path = os.fspath(video)
    if is_frame_sequence(path):
        return first_item(watched(lambda: iter((FrameFolderVideo(path, fps, decoder_threads),)), path))
    if not os.path.exists(path):
        raise VideoReadError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise VideoReadError(f"{path}: the file is empty (0 bytes)")
    if reader == "decord":
        return first_item(watched(lambda: iter((decord_unless_turned(path, decoder_threads),)), path))
    return first_item(watched(lambda: iter((PyAVVideo(path, decoder_threads),)), path))
