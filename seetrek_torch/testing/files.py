"""Rendered frames and paths as files: H.264 videos and HDR HEVC ones written with PyAV, TUM trajectories."""

from __future__ import annotations

import os
from fractions import Fraction
from typing import Iterable, Mapping, Sequence

import av
import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

from ..errors import InputError
from .arguments import describe

__all__ = ["write_video", "write_hdr_video", "write_tum_trajectory", "read_tum_trajectory"]

def write_video(
    frames: Tensor | Iterable[Tensor],
    path: str | os.PathLike,
    fps: float = 30,
    codec: str = "libx264",
    crf: int = 23,
    pix_fmt: str = "yuv420p",
    options: Mapping[str, str] | None = None,
    times: Tensor | Sequence[float] | None = None,
) -> None:
    """Encode RGB frames to a video file with PyAV, one frame at a time.

    Args:
        frames: uint8 ``(T, 3, H, W)`` RGB, or an iterable of uint8 ``(B, 3, H, W)`` chunks (all the same
            ``H, W``) so that a long video never has to be held in memory.
        path: output file; the container follows the suffix (``.mp4``, ``.mkv``, ...).
        fps: frame rate.
        codec: FFmpeg encoder name, e.g. ``"libx264"`` or ``"libsvtav1"``.
        crf: constant rate factor (quality; lower is better and bigger).
        pix_fmt: pixel format of the stream; 4:2:0 formats need even ``H`` and ``W``.
        options: further encoder options, e.g. ``{"preset": "slow"}``.
        times: the second at which each frame is shown, increasing from 0, to the millisecond (a variable frame
            rate, as phones record in dim light; ``fps`` is then only the rate the stream declares); None:
            ``1 / fps`` apart.
    """
    chunks = [frames] if isinstance(frames, Tensor) else frames
    stamps = None if times is None else _milliseconds(times)
    written = 0
    with av.open(os.fspath(path), mode="w") as container:
        stream = None
        for chunk in chunks:
            if not (isinstance(chunk, Tensor) and chunk.dtype == torch.uint8 and chunk.ndim == 4
                    and chunk.shape[1] == 3):
                raise InputError(f"write_video: frames must be uint8 (T, 3, H, W) RGB, got {describe(chunk)}")
            if stream is None:
                stream = _open_stream(container, chunk.shape[2], chunk.shape[3], fps, codec, crf, pix_fmt, options)
                if stamps is not None:  # timestamps to the millisecond, in the encoder and in the container
                    stream.codec_context.time_base = stream.time_base = _MILLISECOND
            if chunk.shape[2:] != (stream.height, stream.width):
                raise InputError(f"write_video: every frame must be {stream.height}x{stream.width}, "
                                 f"got {chunk.shape[2]}x{chunk.shape[3]}")
            if stamps is not None and written + chunk.shape[0] > len(stamps):
                raise InputError(f"write_video: {len(stamps)} times for more frames than that")
            for image in chunk.permute(0, 2, 3, 1).contiguous().numpy():
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                if stamps is not None:
                    frame.pts, frame.time_base = stamps[written], _MILLISECOND
                container.mux(stream.encode(frame))
                written += 1
        if stream is None:
            raise InputError(f"write_video: no frames to write to {os.fspath(path)}")
        if stamps is not None and written != len(stamps):
            raise InputError(f"write_video: {len(stamps)} times for {written} frames")
        container.mux(stream.encode(None))


_MILLISECOND = Fraction(1, 1000)


def _milliseconds(times: Tensor | Sequence[float]) -> list[int]:
    """Frame times in seconds as whole, increasing milliseconds from 0."""
    stamps = [round(float(t) * 1000) for t in (times.tolist() if isinstance(times, Tensor) else times)]
    if not stamps or stamps[0] != 0 or any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise InputError(f"write_video: times must start at 0 and increase by at least a millisecond, "
                         f"got {describe(times)}")
    return stamps


def _open_stream(container, height: int, width: int, fps: float, codec: str, crf: int, pix_fmt: str,
                 options: Mapping[str, str] | None):
    """Add the video stream to ``container`` for frames of ``height x width``."""
    if pix_fmt.startswith("yuv420") and (height % 2 or width % 2):
        raise InputError(f"write_video: {pix_fmt} needs an even height and width, got {height}x{width}")
    stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
    stream.height, stream.width, stream.pix_fmt = height, width, pix_fmt
    stream.options = {"crf": str(crf), **(options or {})}
    return stream


# FFmpeg's transfer codes of the HDR transfers, and BT.2020's codes of primaries and (non-constant luminance) matrix
_HDR_TRANSFERS = {"pq": 16, "hlg": 18}
_BT2020, _UNSPECIFIED = 9, 2  # FFmpeg's codes of colour primaries and matrices
_BT2020_RED, _BT2020_BLUE = 0.2627, 0.0593  # BT.2020's luma coefficients


def write_hdr_video(signal: Tensor, path: str | os.PathLike, transfer: str, fps: float = 30, *,
                    light_level: tuple[int, int] | None = None, mastering_peak_nits: int | None = None,
                    matrix_tagged: bool = True, display_matrix: Sequence[int] | None = None) -> None:
    """Encode HDR frames as a phone records them: HEVC Main 10 (lossless, with B-frames where there are 3 frames or
    more: FFmpeg's mp4 muxer refuses x265's shorter ones), 4:2:0, BT.2020, HLG or PQ tagged.

    The R'G'B' signal becomes limited-range 10-bit Y'CbCr by BT.2020's non-constant-luminance matrix, here, not
    in FFmpeg's scaler, so that what the file holds follows from the signal alone; chroma is the mean of each
    2x2 block.

    Args:
        signal: ``(T, 3, H, W)`` float, non-linear R'G'B' in [0, 1] (BT.2020 primaries); ``H`` and ``W`` even.
        path: output file (``.mp4``, ``.mkv``).
        transfer: ``"hlg"`` or ``"pq"``, written into the stream's colour tags.
        fps: frame rate.
        light_level: the content light level, ``(MaxCLL, MaxFALL)`` in nits, written as HDR10's SEI (None: none).
        mastering_peak_nits: the mastering display's peak luminance in nits, with BT.2020's primaries and a
            0.005-nit black, written as HDR10's SEI (None: none).
        matrix_tagged: whether the stream names its colour matrix (False: unspecified, as some tools write).
        display_matrix: the 9 integers of an mp4's display matrix (FFmpeg's layout), as a phone held upright
            or turned writes it; None: shown as stored.
    """
    if transfer not in _HDR_TRANSFERS:
        raise InputError(f"write_hdr_video: transfer must be one of {sorted(_HDR_TRANSFERS)}, got {transfer!r}")
    if not (isinstance(signal, Tensor) and signal.is_floating_point() and signal.ndim == 4 and signal.shape[1] == 3
            and signal.shape[0] >= 1 and signal.shape[2] % 2 == 0 and signal.shape[3] % 2 == 0):
        raise InputError(f"write_hdr_video: signal must be float (T, 3, H, W) with even H and W, "
                         f"got {describe(signal)}")
    red, green, blue = signal.double().clamp(0.0, 1.0).unbind(1)
    luma = _BT2020_RED * red + (1.0 - _BT2020_RED - _BT2020_BLUE) * green + _BT2020_BLUE * blue
    blue_difference = (blue - luma) / (2.0 * (1.0 - _BT2020_BLUE))
    red_difference = (red - luma) / (2.0 * (1.0 - _BT2020_RED))
    height, width = signal.shape[2:]
    with av.open(os.fspath(path), mode="w") as container:
        rate = Fraction(fps).limit_denominator(1001)
        stream = container.add_stream("libx265", rate=rate)
        stream.height, stream.width, stream.pix_fmt = height, width, "yuv420p10le"
        params = f"lossless=1:bframes={2 if signal.shape[0] >= 3 else 0}:log-level=error"
        if light_level is not None:
            params += f":max-cll={int(light_level[0])},{int(light_level[1])}"
        if mastering_peak_nits is not None:  # chromaticities in 0.00002, luminances in 0.0001 nits
            params += (":master-display=G(8500,39850)B(6550,2300)R(35400,14600)WP(15635,16450)"
                       f"L({int(mastering_peak_nits) * 10000},50)")
        stream.options = {"x265-params": params}
        if display_matrix is not None:
            stream.set_display_matrix(tuple(display_matrix))
        context = stream.codec_context
        context.color_trc, context.color_primaries = _HDR_TRANSFERS[transfer], _BT2020
        context.colorspace = _BT2020 if matrix_tagged else _UNSPECIFIED
        context.color_range = 1  # limited ("tv")
        for index in range(signal.shape[0]):
            planes = [64.0 + 876.0 * luma[index]]
            planes += [512.0 + 896.0 * F.avg_pool2d(d[index][None, None], 2)[0, 0] for d in (blue_difference,
                                                                                           red_difference)]
            frame = av.VideoFrame(width, height, "yuv420p10le")
            frame.pts, frame.time_base = index, 1 / rate  # with B-frames the muxer needs the frames' own pts
            for plane, values in zip(frame.planes, planes):
                rows = np.zeros((plane.height, plane.line_size // 2), dtype="<u2")
                rows[:, : values.shape[1]] = values.round().clamp(0, 1023).numpy()
                plane.update(rows.tobytes())
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def write_tum_trajectory(path: str | os.PathLike, timestamps: Tensor, rotations: Tensor, centers: Tensor) -> None:
    """Write camera-to-world poses in the TUM RGB-D format, one ``t tx ty tz qx qy qz qw`` line per pose.

    Args:
        path: output text file.
        timestamps: ``(T,)`` seconds.
        rotations: ``(T, 3, 3)`` camera-to-world rotations.
        centers: ``(T, 3)`` camera centres.
    """
    count = timestamps.shape[0] if isinstance(timestamps, Tensor) and timestamps.ndim == 1 else -1
    if count < 0 or not (isinstance(rotations, Tensor) and rotations.shape == (count, 3, 3)):
        raise InputError(f"write_tum_trajectory: need timestamps (T,) and rotations (T, 3, 3), got "
                         f"{describe(timestamps)} and {describe(rotations)}")
    if not (isinstance(centers, Tensor) and centers.shape == (count, 3)):
        raise InputError(f"write_tum_trajectory: centers must be ({count}, 3), got {describe(centers)}")
    quaternions = rotation_matrix_to_quaternion(rotations.double())  # (w, x, y, z)
    quaternions = quaternions * torch.where(quaternions[:, :1] < 0, -1.0, 1.0).double()  # one sign per rotation
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, c, q in zip(timestamps.tolist(), centers.double().tolist(), quaternions.tolist()):
        lines.append(f"{t:.6f} {c[0]:.6f} {c[1]:.6f} {c[2]:.6f} {q[1]:.8f} {q[2]:.8f} {q[3]:.8f} {q[0]:.8f}")
    with open(path, "w", encoding="utf-8") as file:
        file.write("\n".join(lines) + "\n")


def read_tum_trajectory(path: str | os.PathLike) -> tuple[Tensor, Tensor, Tensor]:
    """Read a TUM RGB-D trajectory file (``#`` comment lines are skipped).

    Returns:
        timestamps ``(T,)`` float64, rotations ``(T, 3, 3)`` and centres ``(T, 3)`` float32, camera-to-world.
    """
    with open(path, encoding="utf-8") as file:
        rows = [line.split() for line in file if line.strip() and not line.lstrip().startswith("#")]
    if not rows or any(len(row) != 8 for row in rows):
        raise InputError(f"read_tum_trajectory: {os.fspath(path)} needs lines of 8 numbers 't tx ty tz qx qy qz qw'")
    values = torch.tensor([[float(value) for value in row] for row in rows], dtype=torch.float64)
    wxyz = torch.cat([values[:, 7:8], values[:, 4:7]], 1)
    rotations = quaternion_to_rotation_matrix(F.normalize(wxyz, dim=1))
    return values[:, 0], rotations.float(), values[:, 1:4].float()
