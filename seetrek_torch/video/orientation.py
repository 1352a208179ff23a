"""Frames as a player shows them: the display matrix's quarter turns and mirrors, and the sample aspect ratio."""

from __future__ import annotations

import math
import struct
import warnings
from dataclasses import dataclass
from fractions import Fraction

import av
from av.sidedata.sidedata import Type as SideDataType
from torch import Tensor

__all__ = ["Display", "display_of"]

_MIN_SAMPLE_ASPECT = Fraction(1, 8)  # pixel width over height; 1:8 to 8:1 covers every real format


@dataclass(frozen=True)
class Display:
    """How a player shows a stored frame: stretched to square pixels, then turned.

    Attributes:
        sample_aspect: the width of a stored pixel over its height; the stretched frame is
            ``round(W * sample_aspect)`` wide (halves up, at least 1) and as tall as the stored one, the
            way players stretch anamorphic video.
        transpose: the stretched frame's rows become its columns (a quarter turn, or a mirror about a diagonal).
        flip_rows: then the rows are reversed (top to bottom).
        flip_columns: then the columns are reversed (left to right).
    """

    sample_aspect: Fraction = Fraction(1)
    transpose: bool = False
    flip_rows: bool = False
    flip_columns: bool = False

    @property
    def is_plain(self) -> bool:
        """Whether frames are shown as stored: square pixels, not turned."""
        return self == Display()

    def stretched_size(self, height: int, width: int) -> tuple[int, int]:
        """``(h, w)`` of a stored ``height x width`` frame stretched to square pixels, before it is turned."""
        return height, max(1, math.floor(width * self.sample_aspect + Fraction(1, 2)))

    def shown_size(self, height: int, width: int) -> tuple[int, int]:
        """``(h, w)`` of a stored ``height x width`` frame as shown."""
        return self.unturned_size(self.stretched_size(height, width))

    def unturned_size(self, size: tuple[int, int]) -> tuple[int, int]:
        """``(h, w)`` an image must have to be ``size`` once turned (the same map both ways)."""
        return (size[1], size[0]) if self.transpose else size

    def turn(self, image: Tensor) -> Tensor:
        """A stretched image as shown: a transposed view, copied once where rows or columns are reversed.

        Args:
            image: ``(..., H, W)``.

        Returns:
            ``(..., W, H)`` if :attr:`transpose`, else ``(..., H, W)``.
        """
        if self.transpose:
            image = image.transpose(-2, -1)
        flipped = [dim for dim, flip in ((-2, self.flip_rows), (-1, self.flip_columns)) if flip]
        return image.flip(flipped) if flipped else image


def display_of(frame: av.VideoFrame, stream: av.video.stream.VideoStream, name: str) -> Display:
    """The :class:`Display` of a video stream, from its first decoded ``frame``; ``name`` for a warning.

    The display matrix is the frame's side data: FFmpeg's decoder (FFmpeg 8 in PyAV 18) attaches the
    container's (an mp4 or mov ``tkhd`` matrix) or the bitstream's (H.264/HEVC display orientation) to the
    frames it decodes. It maps a stored pixel ``(p, q)`` (column, row) to the shown one ``(a p + c q + x,
    b p + d q + y)`` (FFmpeg's ``libavutil/display.h``, fixed point, row-major ``a b u c d v x y w``): the mp4
    of a phone held upright has ``b = 1, c = -1``, shown turned 90 degrees clockwise (FFmpeg's
    ``av_display_rotation_get`` and PyAV's ``frame.rotation`` call it -90, counter-clockwise), as ffmpeg's autorotation
    (``transpose=clock``) and players show it. A matrix that turns by other than quarter turns is shown
    turned by the nearest one, with a warning. The sample aspect ratio is the stream's (FFmpeg's
    ``av_guess_sample_aspect_ratio``: the container's, else the bitstream's); unknown counts as square,
    and so, with a warning, does one beyond 1:8 or 8:1, which no real format has (a bogus 255:1 would make
    a 640-wide frame 163,200 pixels wide).
    """
    side_data = frame.side_data.get(SideDataType.DISPLAYMATRIX)
    sample_aspect = stream.sample_aspect_ratio
    if sample_aspect and not _MIN_SAMPLE_ASPECT <= sample_aspect <= 1 / _MIN_SAMPLE_ASPECT:
        warnings.warn(f"{name}: sample aspect ratio {sample_aspect} is implausible; pixels are taken as square",
                      stacklevel=2)
        sample_aspect = None
    if not sample_aspect or sample_aspect <= 0:
        sample_aspect = Fraction(1)
    if side_data is None:
        return Display(Fraction(sample_aspect))
    a, b, _, c, d, *_ = struct.unpack("=9i", bytes(side_data))
    degrees = math.degrees(math.atan2(b, a))
    if (a or b) and abs(degrees - 90 * round(degrees / 90)) > 1:
        warnings.warn(f"{name}: the display matrix turns frames by {degrees:.1f} degrees clockwise; they are "
                      f"shown turned by the nearest quarter turn", stacklevel=2)
    if abs(b) + abs(c) > abs(a) + abs(d):  # stored columns run down the shown frame
        return Display(Fraction(sample_aspect), transpose=True, flip_rows=b < 0, flip_columns=c < 0)
    return Display(Fraction(sample_aspect), flip_rows=d < 0, flip_columns=a < 0)
