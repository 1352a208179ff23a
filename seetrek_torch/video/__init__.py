"""Reading videos: files (PyAV, decord) and frame tensors as sampled scans and reads by index, frames as shown.

Frames of files come out as players show them (:mod:`.orientation`), HDR ones tone-mapped to SDR
(:mod:`.tone_mapping`); every open, scan and read of a file runs under the decode watchdog (:mod:`.watchdog`).
"""

from .readers import READERS, open_video
from .source import VideoInfo, VideoSource
from .watchdog import DECODE_TIMEOUT_ENV, decode_timeout, stalled_decoders

__all__ = ["VideoInfo", "VideoSource", "open_video", "READERS", "decode_timeout", "stalled_decoders",
           "DECODE_TIMEOUT_ENV"]
