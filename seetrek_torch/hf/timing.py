"""The keyframes' true times for processors that take them as one video: video metadata, seconds per temporal patch.

Without them a transformers video processor assumes 24 fps and frames 0..K-1: Qwen2.5-VL's temporal
positions then say the whole walk took a third of a second, Qwen3-VL's timestamps count tenths of seconds.
"""

from __future__ import annotations

from typing import Any, Optional

import torch

from ..video.source import STEADY_S

__all__ = ["keyframe_times", "video_metadata", "seconds_per_temporal_patch", "MILLISECONDS"]


def _source(result: Any) -> tuple[float, int]:
    """(fps, frame count) of the video a SeeTrekResult or a plain-frames fallback came from."""
    analysis = getattr(result, "analysis", None)
    source = analysis if analysis is not None else result
    return float(source.fps), int(source.num_frames)


def keyframe_times(result: Any, repeat: int = 1) -> torch.Tensor:
    """(K * repeat,) float64 seconds of the frames of the keyframes' video block, each keyframe ``repeat`` times:
    the times they are shown at (``VideoAnalysis.frame_times``, ``UniformFrames.keyframe_times``)."""
    analysis = getattr(result, "analysis", None)
    if analysis is None:  # the plain-frames fallback
        times = result.keyframe_times
    else:
        times = analysis.frame_times[torch.searchsorted(analysis.frame_indices, result.keyframe_indices)]
    return times.repeat_interleave(repeat)


MILLISECONDS = 1000.0  # the clock of the metadata of a variable frame rate's keyframes


def video_metadata(result: Any, repeat: int = 1) -> dict[str, Any]:
    """transformers' video metadata of the keyframes' video block (``video_metadata=`` of a processor call).

    Processors read a frame's time as ``frames_indices[i] / fps`` (``VideoMetadata.timestamps``: Qwen3-VL's
    ``<t seconds>``, Kimi-K2.5's clock times) and a sampling rate as ``len(frames_indices) / total_num_frames
    * fps``. Where the keyframes' times are their frame numbers at the rate (within
    :data:`~seetrek_torch.video.source.STEADY_S`: a constant frame rate, tensors),
    the metadata is the source's; where they are not (a variable frame rate), it counts on a millisecond
    clock, so that those reads give the true times and the same rate.

    Returns:
        ``fps``: the source's, or :data:`MILLISECONDS`; ``frames_indices``: every frame of the block (each
        keyframe ``repeat`` times) as its source frame number, or its time in whole milliseconds;
        ``total_num_frames``: the source's frames, or its length in milliseconds; ``duration``: the source's
        length in seconds (frames over the mean rate).
    """
    fps, num_frames = _source(result)
    duration = num_frames / fps
    indices = result.keyframe_indices.repeat_interleave(repeat)
    times = keyframe_times(result, repeat)
    if bool(((times - indices.double() / fps).abs() <= STEADY_S).all()):
        return {"fps": fps, "frames_indices": indices.tolist(), "total_num_frames": num_frames, "duration": duration}
    ticks = (times * MILLISECONDS).round().long().tolist()
    return {"fps": MILLISECONDS, "frames_indices": ticks, "total_num_frames": round(duration * MILLISECONDS),
            "duration": duration}


def seconds_per_temporal_patch(result: Any, patch: int, repeat: int = 1) -> Optional[float]:
    """Qwen2.5-VL's ``second_per_grid_ts`` of the keyframes' video block; None for a block of one patch.

    Its temporal positions are evenly spaced, one step per ``patch`` frames; the step is the time from the
    first patch to the last over their count, each patch at the mean time of its frames (the processor pads
    the block with its last frame to whole patches).
    """
    times = keyframe_times(result, repeat)
    times = torch.cat([times, times[-1:].expand((-times.numel()) % patch)])
    centres = times.reshape(-1, patch).mean(dim=1)
    if centres.numel() < 2:
        return None
    return float((centres[-1] - centres[0]) / (centres.numel() - 1))
