"""HDR video as an SDR player shows it: HLG and PQ frames (BT.2100) mapped to BT.709 frames.

Phones record HDR by default (HEVC Main 10, BT.2020 primaries, HLG or PQ transfer). Read as plain video,
such frames look flat and washed out (HLG) or dark and grey (PQ), and their colours are those of another
gamut. Players tone-map them for an SDR screen; so does the reader, at decoding, before any stage sees them:

1. the signal to display light: PQ's EOTF (SMPTE ST 2084, absolute nits), or HLG's inverse OETF and its
   OOTF for the nominal 1000-nit display of BT.2100 (system gamma 1.2);
2. HDR reference white (203 nits, BT.2408; 75% of the HLG signal) has the light of SDR white;
3. the source primaries to BT.709's, in linear light (BT.2087); colours outside BT.709 are clipped;
4. light above :data:`KNEE` of SDR white's is compressed smoothly towards white, on the largest of the
   three channels so that hues keep their ratios, reaching white's light at the stream's peak: HLG's 1000
   nits; PQ's from the stream's content light level (MaxCLL), else its mastering display's peak, else
   :data:`PQ_DEFAULT_PEAK_NITS`. Highlights stay apart instead of clipping to flat white, as far as 8 bits
   allow: a dozen levels lie above reference white, the last from ~0.8 of a 1000-nit peak (~0.4 of a
   4000-nit one) up. Reference white itself ends at 90% of SDR white's light (about grey 244);
5. display light to the signal of a BT.1886 display (gamma 2.4), rounded to 8 bits.

SDR video, whatever its bit depth, is not touched. The map is chosen from a stream's first frame: a stream
that changes its colour tags or its light level mid-way keeps the first frame's.
"""

from __future__ import annotations

import functools
import math
import struct
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from av.sidedata.sidedata import Type as SideDataType
from torch import Tensor

__all__ = ["ToneMap", "is_hdr", "tone_map_of", "content_peak_nits", "HDR_TRANSFER_CODES", "KNEE",
           "REFERENCE_WHITE_NITS", "PQ_DEFAULT_PEAK_NITS"]

REFERENCE_WHITE_NITS = 203.0  # BT.2408: HDR reference (graphics) white, shown as SDR white
HLG_PEAK_NITS = 1000.0  # BT.2100: the nominal peak of the HLG display whose OOTF the map follows
HLG_SYSTEM_GAMMA = 1.2  # BT.2100's gamma for a 1000-nit display
SDR_GAMMA = 2.4  # BT.1886
KNEE = 0.8  # display light (SDR white = 1) above which highlights are compressed
PQ_DEFAULT_PEAK_NITS = 1000.0  # PQ streams that state no light level: BT.2408's common mastering peak

# FFmpeg's codes (AVColorTransferCharacteristic, AVColorPrimaries)
HDR_TRANSFER_CODES = {"pq": 16, "hlg": 18}
_TRANSFERS = {code: name for name, code in HDR_TRANSFER_CODES.items()}
_BT709, _UNSPECIFIED, _BT2020, _P3_D65 = 1, 2, 9, 12
# CIE xy chromaticities of the red, green and blue primaries; all three with the D65 white point
_PRIMARIES = {
    _BT709: ((0.640, 0.330), (0.300, 0.600), (0.150, 0.060)),
    _BT2020: ((0.708, 0.292), (0.170, 0.797), (0.131, 0.046)),
    _P3_D65: ((0.680, 0.320), (0.265, 0.690), (0.150, 0.060)),
}
_D65 = (0.3127, 0.3290)

# BT.2100 HLG
_HLG_A = 0.17883277
_HLG_B = 1.0 - 4.0 * _HLG_A
_HLG_C = 0.5 - _HLG_A * math.log(4.0 * _HLG_A)
# SMPTE ST 2084 (PQ)
_PQ_M1, _PQ_M2 = 2610.0 / 16384.0, 2523.0 / 4096.0 * 128.0
_PQ_C1, _PQ_C2, _PQ_C3 = 3424.0 / 4096.0, 2413.0 / 4096.0 * 32.0, 2392.0 / 4096.0 * 32.0
_PQ_PEAK_NITS = 10000.0


def _xyz(x: float, y: float) -> Tensor:
    """(3,) float64: CIE XYZ of chromaticity ``(x, y)`` at ``Y = 1``."""
    return torch.tensor([x / y, 1.0, (1.0 - x - y) / y], dtype=torch.float64)


def _rgb_to_xyz(primaries: tuple[tuple[float, float], ...]) -> Tensor:
    """(3, 3) float64: linear RGB of these primaries (D65 white) to CIE XYZ, white at Y = 1."""
    corners = torch.stack([_xyz(*xy) for xy in primaries], 1)
    gains = torch.linalg.solve(corners, _xyz(*_D65))
    return corners * gains


_ENCODE_STEPS = 4095  # the 8-bit encoding looked up by the square root of light (ToneMap.encode)
_BLOCK_PIXELS = 32768  # pixels mapped at a time


@dataclass(frozen=True, eq=False)
class ToneMap:
    """The map of one HDR stream's frames to SDR (module docstring), by look-up tables where it is per channel.

    Attributes:
        transfer: ``"hlg"`` or ``"pq"``.
        peak: the stream's peak display light in units of reference white, where highlights reach SDR white.
        to_bt709: (3, 3) float32, linear RGB of the stream's primaries to linear BT.709 RGB.
        luminance: (3,) float32, the luminance of each of the stream's linear primaries (HLG's OOTF).
        decode: (65536,) float32, a channel's 16-bit signal to its light: PQ's display light in units of
            reference white, HLG's scene light in [0, 1].
        encode: (4096,) uint8, the square root of display light (SDR white = 1) on 4095 steps to its 8-bit
            BT.1886 signal (under 0.1 grey level off the exact encoding).
    """

    transfer: str
    peak: float
    to_bt709: np.ndarray
    luminance: np.ndarray
    decode: np.ndarray
    encode: np.ndarray

    @classmethod
    @functools.lru_cache(maxsize=8)  # its tables take a few ms to build, once per stream kind, not per opened file
    def for_stream(cls, transfer: str, primaries: int, peak_nits: float) -> "ToneMap":
        """The map of ``transfer`` (``"hlg"``, ``"pq"``) frames of FFmpeg's ``primaries`` code (BT.709, BT.2020,
        P3-D65) whose highlights peak at ``peak_nits``."""
        source = _rgb_to_xyz(_PRIMARIES[primaries])
        to_bt709 = torch.linalg.solve(_rgb_to_xyz(_PRIMARIES[_BT709]), source)
        signal = torch.arange(65536, dtype=torch.float64) / 65535.0
        roots = torch.arange(_ENCODE_STEPS + 1, dtype=torch.float64) / _ENCODE_STEPS
        encode = (roots.pow(2.0 / SDR_GAMMA) * 255.0).round().to(torch.uint8)
        peak = max(peak_nits, REFERENCE_WHITE_NITS) / REFERENCE_WHITE_NITS
        tables = [to_bt709.float().numpy(), source[1].float().numpy(),
                  _signal_to_light(signal, transfer).float().numpy(), encode.numpy()]
        for table in tables:  # shared by every stream of the kind (the cache)
            table.flags.writeable = False
        return cls(transfer, peak, *tables)

    def __call__(self, signal: np.ndarray) -> Tensor:
        """SDR frame of an HDR one.

        Args:
            signal: ``(3, H, W)`` uint16, the stream's non-linear R'G'B' (FFmpeg's 16-bit RGB).

        Returns:
            ``(3, H, W)`` uint8 BT.709 RGB.
        """
        flat = signal.reshape(3, -1)
        sdr = np.empty(flat.shape, dtype=np.uint8)
        # in blocks whose float temporaries stay in the cache: HLG 640x480 in ~10 against 19 ms whole, 1920x1080
        # in ~57 against 85 (one thread, AMD EPYC with AVX2)
        for start in range(0, flat.shape[1], _BLOCK_PIXELS):
            block = slice(start, start + _BLOCK_PIXELS)
            sdr[:, block] = self._map(flat[:, block])
        return torch.from_numpy(sdr.reshape(signal.shape))

    def _map(self, signal: np.ndarray) -> np.ndarray:
        """uint16 ``(3, P)`` signal -> uint8 ``(3, P)`` SDR."""
        light = self.decode[signal]
        bt709 = self.to_bt709 @ light
        if self.transfer == "hlg":  # the OOTF: a gain by the scene luminance, to display light
            scene_luminance = np.maximum(self.luminance @ light, np.float32(1e-12))
            gain = np.exp(np.log(scene_luminance) * np.float32(HLG_SYSTEM_GAMMA - 1.0))  # faster than np.power
            gain *= np.float32(HLG_PEAK_NITS / REFERENCE_WHITE_NITS)
            bt709 *= gain
        np.maximum(bt709, np.float32(0.0), out=bt709)  # outside BT.709's gamut
        _compress_highlights(bt709, self.peak)
        roots = np.sqrt(bt709, out=bt709)
        roots *= np.float32(_ENCODE_STEPS)
        roots += np.float32(0.5)
        return self.encode[roots.astype(np.uint16)]


def _signal_to_light(signal: Tensor, transfer: str) -> Tensor:
    """float64 ``(N,)`` signal in [0, 1] to each channel's light, float64 ``(N,)``: PQ's display light in units
    of reference white, HLG's scene light in [0, 1] (its inverse OETF)."""
    if transfer == "pq":
        power = signal.pow(1.0 / _PQ_M2)
        ratio = (power - _PQ_C1).clamp_(min=0.0) / (_PQ_C2 - _PQ_C3 * power)
        return ratio.pow_(1.0 / _PQ_M1).mul_(_PQ_PEAK_NITS / REFERENCE_WHITE_NITS)
    high = (torch.exp((signal - _HLG_C) / _HLG_A) + _HLG_B) / 12.0
    return torch.where(signal <= 0.5, signal.square() / 3.0, high)


def _compress_highlights(light: np.ndarray, peak: float) -> None:
    """float32 light ``(3, P)`` (SDR white = 1) above :data:`KNEE` on the largest channel rolled off in place,
    reaching 1 at ``peak`` (> 1), with slope 1 at the knee; a pixel's channels are scaled together.

    Over the knee, in units of the headroom ``1 - k``: ``u = (m - k) / (1 - k)`` goes to
    ``u (1 + u / U^2) / (1 + u)`` (Reinhard's curve with its white at ``U = (peak - k) / (1 - k)``), rising
    throughout, 1 at ``U``; light past the peak clips.
    """
    headroom = np.float32(1.0 - KNEE)
    largest = np.maximum(np.maximum(light[0], light[1]), light[2])
    over = np.maximum(largest - np.float32(KNEE), np.float32(0.0))
    over /= headroom
    white = np.float32((peak - KNEE) / (1.0 - KNEE))
    rolled = over * (np.float32(1.0) + over / (white * white)) / (np.float32(1.0) + over)
    rolled *= headroom
    rolled += np.float32(KNEE)
    light *= rolled / np.maximum(largest, np.float32(KNEE))  # 1 at or under the knee
    np.minimum(light, np.float32(1.0), out=light)


def content_peak_nits(frame) -> float | None:
    """The peak light an HDR ``frame`` (``av.VideoFrame``) states in its side data, in nits: its content light
    level's MaxCLL, else its mastering display's peak luminance; None where it states neither."""
    side_data = frame.side_data
    for kind, read in ((SideDataType.CONTENT_LIGHT_LEVEL, _max_cll),
                       (SideDataType.MASTERING_DISPLAY_METADATA, _mastering_peak)):
        if kind in side_data:
            nits = read(bytes(side_data[kind]))
            if nits is not None and nits > 0:
                return nits
    return None


def _max_cll(payload: bytes) -> float | None:
    """FFmpeg's AVContentLightMetadata: MaxCLL and MaxFALL as unsigned ints, in nits."""
    return float(struct.unpack_from("=I", payload)[0]) if len(payload) >= 4 else None


def _mastering_peak(payload: bytes) -> float | None:
    """FFmpeg's AVMasteringDisplayMetadata: primaries and white point (8 rationals), minimum and maximum
    luminance (rationals, nits), then whether the primaries and the luminances are set (ints)."""
    if len(payload) < 88:
        return None
    numerator, denominator = struct.unpack_from("=ii", payload, 72)
    has_luminance, = struct.unpack_from("=i", payload, 84)
    return numerator / denominator if has_luminance and denominator > 0 else None


def is_hdr(color_trc: int) -> bool:
    """Whether frames of FFmpeg's transfer code ``color_trc`` are HDR (HLG or PQ) and get tone-mapped."""
    return int(color_trc) in _TRANSFERS


def tone_map_of(color_trc: int, color_primaries: int, path: str, peak_nits: float | None = None) -> ToneMap | None:
    """The map of a stream whose frames carry FFmpeg's transfer and primaries codes, or None for SDR.

    HDR frames of unspecified primaries are taken as BT.2020 (BT.2100's); of primaries other than BT.709,
    BT.2020 and P3-D65, likewise, with a warning naming ``path``. ``peak_nits`` is a PQ stream's stated peak
    (:func:`content_peak_nits`; None: :data:`PQ_DEFAULT_PEAK_NITS`); HLG's is its nominal display's, 1000 nits.
    """
    if not is_hdr(color_trc):
        return None
    primaries = int(color_primaries)
    if primaries not in _PRIMARIES:
        if primaries != _UNSPECIFIED:
            warnings.warn(f"{path}: HDR frames with colour primaries {primaries} (FFmpeg's code), which the "
                          f"reader does not know: taken as BT.2020's", stacklevel=3)
        primaries = _BT2020
    transfer = _TRANSFERS[int(color_trc)]
    if transfer == "hlg":
        peak = HLG_PEAK_NITS
    else:
        peak = min(float(peak_nits), _PQ_PEAK_NITS) if peak_nits is not None else PQ_DEFAULT_PEAK_NITS
    return ToneMap.for_stream(transfer, primaries, peak)
