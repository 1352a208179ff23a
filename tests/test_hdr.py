"""HDR phone videos (HEVC Main 10, BT.2020, HLG or PQ) come out as an SDR player shows them.

The files hold the HDR signal of a known SDR picture, made here from the standards' forward formulas (BT.1886,
BT.2087, BT.2100, SMPTE ST 2084, BT.2408's 203-nit reference white): decoding must give the picture back.
"""

import warnings

import av

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from skimage import data

from seetrek_torch.video import open_video
from seetrek_torch.testing import write_hdr_video
from seetrek_torch.video.decord_reader import decord_unless_turned
from seetrek_torch.video.grey import grey_frames
from seetrek_torch.video import pyav_reader
from seetrek_torch.video.pyav_reader import PyAVVideo
from seetrek_torch.video.tone_mapping import HDR_TRANSFER_CODES, ToneMap, content_peak_nits, tone_map_of

REFERENCE_WHITE_NITS = 203.0
BT709_TO_BT2020 = np.array([[0.6274, 0.3293, 0.0433], [0.0691, 0.9195, 0.0114], [0.0164, 0.0880, 0.8956]])  # BT.2087
BT2020_LUMA = np.array([0.2627, 0.6780, 0.0593])
# SMPTE ST 2084 (PQ) and BT.2100 HLG constants
PQ_M1, PQ_M2 = 2610 / 16384, 2523 / 4096 * 128
PQ_C1, PQ_C2, PQ_C3 = 3424 / 4096, 2413 / 4096 * 32, 2392 / 4096 * 32
HLG_A = 0.17883277
HLG_B, HLG_C = 1 - 4 * HLG_A, 0.5 - HLG_A * np.log(4 * HLG_A)
BLOCK = 8  # the picture is made of 8x8 blocks of one colour: 4:2:0 chroma and its upsampling keep their insides


def sdr_picture(frames: int = 2) -> torch.Tensor:
    """uint8 (T, 3, 192, 256): the astronaut in blocks, at most grey 224 (below the tone map's highlight knee),
    shifted by a block from frame to frame; more pixels than the tone map takes at a time."""
    small = torch.from_numpy(data.astronaut()).permute(2, 0, 1)[None].float()
    small = F.interpolate(small, size=(192 // BLOCK, 256 // BLOCK), mode="area")
    picture = F.interpolate(small, scale_factor=BLOCK, mode="nearest")[0] * (224.0 / 255.0)
    return torch.stack([picture.roll(t * BLOCK, dims=2) for t in range(frames)]).round().to(torch.uint8)


def hdr_signal(sdr: torch.Tensor, transfer: str) -> torch.Tensor:
    """The HDR signal (T, 3, H, W) float64 that shows ``sdr``'s light, its white at HDR reference white."""
    light = (sdr.double().numpy() / 255.0) ** 2.4  # BT.1886 display light, SDR white = 1
    nits = np.einsum("ij,tjhw->tihw", BT709_TO_BT2020, light) * REFERENCE_WHITE_NITS
    if transfer == "pq":
        signal = pq_signal(nits)
    else:  # HLG: the inverse of the OOTF of a 1000-nit display (gamma 1.2), then the OETF
        display_luminance = np.einsum("j,tjhw->thw", BT2020_LUMA, nits)[:, None] / 1000.0
        scene_luminance = np.maximum(display_luminance, 1e-12) ** (1 / 1.2)
        scene = nits / 1000.0 / scene_luminance ** 0.2
        high = HLG_A * np.log(np.maximum(12 * scene - HLG_B, 1e-12)) + HLG_C
        signal = np.where(scene <= 1 / 12, np.sqrt(3 * scene), high)
    return torch.from_numpy(signal)


def pq_signal(nits):
    """PQ's inverse EOTF: the signal in [0, 1] of display light in nits."""
    power = (nits / 10000.0) ** PQ_M1
    return ((PQ_C1 + PQ_C2 * power) / (1 + PQ_C3 * power)) ** PQ_M2


def insides(frames: torch.Tensor) -> torch.Tensor:
    """The pixels of each block away from its edges: (T, 3, H / 8 * 4, W / 8 * 4)."""
    t, c, h, w = frames.shape
    blocks = frames.reshape(t, c, h // BLOCK, BLOCK, w // BLOCK, BLOCK)[:, :, :, 2:-2, :, 2:-2]
    return blocks.reshape(t, c, h // BLOCK * (BLOCK - 4), w // BLOCK * (BLOCK - 4))


@pytest.mark.parametrize("transfer,matrix_tagged", [("hlg", True), ("pq", True), ("hlg", False)])
def test_an_hdr_video_shows_the_sdr_picture_its_signal_carries(tmp_path, transfer, matrix_tagged):
    # a stream that leaves its colour matrix unspecified has BT.2100's (BT.2020 NCL), not swscale's BT.601
    sdr = sdr_picture()
    signal = hdr_signal(sdr, transfer)
    path = tmp_path / f"{transfer}.mp4"
    write_hdr_video(signal, path, transfer, matrix_tagged=matrix_tagged)
    with open_video(path) as source:
        frames = torch.cat([chunk for _, chunk in source.iter_sampled(1)])
        assert source.read([1]).equal(frames[1:])
    error = (insides(frames).int() - insides(sdr).int()).abs()
    assert error.float().mean() <= 1.0 and error.max() <= 3, (error.float().mean(), error.max())
    # the stored signal read as an SDR picture, as before tone mapping: far off
    as_stored = (insides(signal.float()) * 255).round() - insides(sdr).float()
    assert as_stored.abs().mean() > 10


def test_hdr_highlights_roll_off_to_white_at_the_peak_instead_of_clipping(tmp_path):
    # a grey ramp of the HLG signal from 0 to its peak: SDR grey rises throughout, reaches white at the peak
    ramp = torch.linspace(0.0, 1.0, 64, dtype=torch.float64).repeat_interleave(2)
    signal = ramp.expand(1, 3, 16, -1).contiguous()
    path = tmp_path / "ramp.mp4"
    write_hdr_video(signal, path, "hlg")
    with open_video(path) as source:
        row = source.read([0])[0, :, 8].int()
    assert (row[0] == row[1]).all() and (row[1] == row[2]).all()  # grey stays grey
    grey = row[0, ::2]
    assert (grey[1:] >= grey[:-1]).all() and grey[0] <= 1 and grey[-1] == 255
    reference_white = grey[round(0.75 * 63)]  # 75% of the HLG signal, 203 nits: rolled off a little
    assert 240 <= reference_white <= 248
    # above reference white the highlights still differ instead of clipping to one level, up to the peak
    assert grey[round(0.95 * 63)] < 255 and len(set(grey[round(0.75 * 63):].tolist())) >= 8


def pq_patch_of(nits: float) -> torch.Tensor:
    """(1, 3, 16, 16) float64: the PQ signal of a grey of ``nits``."""
    return torch.full((1, 3, 16, 16), pq_signal(nits), dtype=torch.float64)


@pytest.mark.parametrize("light_level,mastering_peak_nits,peak", [
    (None, None, None), ((4000, 400), None, 4000.0), (None, 4000, 4000.0), ((1500, 400), 4000, 1500.0)])
def test_pq_highlights_reach_white_at_the_peak_the_stream_states(tmp_path, light_level, mastering_peak_nits, peak):
    # the stated peak: MaxCLL (not MaxFALL), else the mastering display's; none: a 1000-nit grey is the peak
    # (white), a highlight of a stream mastered brighter
    path = tmp_path / "pq.mp4"
    write_hdr_video(pq_patch_of(1000.0), path, "pq", light_level=light_level, mastering_peak_nits=mastering_peak_nits)
    with av.open(str(path)) as container:
        assert content_peak_nits(next(container.decode(video=0))) == peak
    with open_video(path) as source:
        grey = source.read([0])[0, :, 4:12, 4:12]
    assert (grey == 255).all() if peak is None else (grey <= 254).all() and (grey >= 250).all()


def grey_nits(signal: np.ndarray, transfer: str) -> np.ndarray:
    """The display light in nits of a grey of each signal in [0, 1] (PQ's EOTF; HLG's on a 1000-nit display)."""
    if transfer == "pq":
        power = signal ** (1 / PQ_M2)
        return 10000.0 * (np.maximum(power - PQ_C1, 0.0) / (PQ_C2 - PQ_C3 * power)) ** (1 / PQ_M1)
    scene = np.where(signal <= 0.5, signal ** 2 / 3, (np.exp((signal - HLG_C) / HLG_A) + HLG_B) / 12)
    return 1000.0 * scene ** 1.2


@pytest.mark.parametrize("transfer,peak_nits", [("hlg", None), ("pq", None), ("pq", 4000.0)])
def test_the_tone_curve_rises_over_every_signal_and_whitens_near_the_peak(transfer, peak_nits):
    # a curve that ignores the peak (an exponential roll-off) turned everything above ~315 nits white
    tone_map = tone_map_of(HDR_TRANSFER_CODES[transfer], 9, "ramp.mp4", peak_nits)
    signal = np.arange(0, 65536, 16, dtype=np.uint16)
    grey = tone_map(np.broadcast_to(signal, (3, 1, signal.size)).copy())[0, 0].numpy()
    assert (np.diff(grey.astype(int)) >= 0).all() and grey[0] == 0
    nits = grey_nits(signal / 65535.0, transfer)
    peak = peak_nits or 1000.0
    first_white = nits[np.argmax(grey == 255)]
    # in 8 bits the last level spans the top of Reinhard's curve: from ~0.8 of a 1000-nit peak, ~0.4 of 4000
    assert 0.35 * peak <= first_white <= peak, (first_white, peak)
    assert len(set(grey[nits >= REFERENCE_WHITE_NITS].tolist())) >= 10


def test_hdr_grey_for_odometry_is_the_grey_of_the_shown_frames(tmp_path, monkeypatch):
    # FFmpeg's luma of an HDR frame is the HDR signal's: not asked for at all
    def no_decoder_grey(*args):
        raise AssertionError("FFmpeg's grey taken for an HDR frame")

    monkeypatch.setattr(pyav_reader, "_decoder_grey", no_decoder_grey)
    sdr = sdr_picture()
    path = tmp_path / "hlg.mp4"
    write_hdr_video(hdr_signal(sdr, "hlg"), path, "hlg")
    with open_video(path) as source:
        (_, frames, grey), = list(source.iter_sampled_with_grey(1, (96, 128)))
    assert torch.equal(grey, grey_frames(frames, (96, 128)))


def test_decord_leaves_hdr_files_to_pyav(tmp_path):
    path = tmp_path / "pq.mp4"
    write_hdr_video(hdr_signal(sdr_picture(1), "pq"), path, "pq")
    assert isinstance(decord_unless_turned(str(path), None), PyAVVideo)


def test_the_gamut_map_is_bt2407s():
    bt2020_to_bt709 = np.array([[1.6605, -0.5876, -0.0728], [-0.1246, 1.1329, -0.0083], [-0.0182, -0.1006, 1.1187]])
    assert np.abs(ToneMap.for_stream("hlg", 9, 1000.0).to_bt709 - bt2020_to_bt709).max() < 2e-4


def test_sdr_tags_are_not_tone_mapped_and_unknown_hdr_primaries_warn():
    assert tone_map_of(1, 1, "sdr.mp4") is None and tone_map_of(14, 9, "ten_bit_sdr.mp4") is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(tone_map_of(18, 2, "unspecified.mp4").to_bt709,
                              ToneMap.for_stream("hlg", 9, 1000.0).to_bt709)
    with pytest.warns(UserWarning, match="odd.mp4: HDR frames with colour primaries 5"):
        assert tone_map_of(16, 5, "odd.mp4").transfer == "pq"


def test_a_phone_held_upright_hdr_video_comes_out_turned_and_tone_mapped(tmp_path):
    # HLG with B-frames and the display matrix of a phone held upright: the plain file's frames, turned a
    # quarter clockwise, in reads, scans and the scan's grey
    signal = hdr_signal(sdr_picture(6), "hlg")
    height = signal.shape[2]
    one = 1 << 16
    upright = (0, one, 0, -one, 0, 0, height * one, 0, 1 << 30)
    write_hdr_video(signal, tmp_path / "plain.mp4", "hlg")
    write_hdr_video(signal, tmp_path / "upright.mp4", "hlg", display_matrix=upright)
    with open_video(tmp_path / "plain.mp4") as source:
        plain = source.read(range(6))
    error = (insides(plain).int() - insides(sdr_picture(6)).int()).abs()  # B-frames in their shown order
    assert error.float().mean() <= 1.0 and error.max() <= 3
    expected = torch.rot90(plain, k=-1, dims=(2, 3))
    with av.open(str(tmp_path / "upright.mp4")) as container:
        assert container.streams.video[0].codec_context.has_b_frames
    with open_video(tmp_path / "upright.mp4") as source:
        assert source.info.height == 256 and source.info.width == 192
        assert source.read([4, 1]).equal(expected[[4, 1]])
        _, frames, grey = [torch.cat(part) for part in zip(*source.iter_sampled_with_grey(2, (64, 48)))]
    assert frames.equal(expected[::2]) and torch.equal(grey, grey_frames(frames, (64, 48)))
