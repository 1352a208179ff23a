"""Frames at the times players show them: a phone's variable frame rate, read from the stream's timestamps."""

import re
import warnings
from pathlib import Path

import av
import pytest
import torch

from seetrek_torch import SeeTrek
from seetrek_torch.collate import uniform_frames
from seetrek_torch.errors import InputError
from seetrek_torch.geometry.intrinsics import default_intrinsics
from seetrek_torch.hf.timing import keyframe_times
from seetrek_torch.testing import render_room, smooth_path, write_tum_trajectory, write_video
from seetrek_torch.video import open_video

# a phone in dim light: 30 frames a second for a second and a half, then 12 (a frame every 1/12 s)
SLOWED_AT = 45
TIMES = torch.cat([torch.arange(SLOWED_AT) / 30, SLOWED_AT / 30 + torch.arange(1, 91 - SLOWED_AT) / 12]).double()


def _decord_available() -> bool:
    try:
        import decord  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def walk_frames() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The conftest walk's 90 frames (320x240) with their camera-to-world rotations and centres."""
    rotations, centers = smooth_path(900)
    size = (240, 320)
    frames = render_room(rotations[:90], centers[:90], default_intrinsics(*size).float(), size)
    return frames, rotations[:90].double(), centers[:90].double()


@pytest.fixture(scope="module")
def slowing_walk(walk_frames, tmp_path_factory):
    """The walk written with the times of :data:`TIMES` (a variable frame rate), and a TUM file of its true
    poses at those times."""
    frames, rotations, centers = walk_frames
    folder = tmp_path_factory.mktemp("vfr")
    write_video(frames, folder / "slowing.mp4", fps=30, times=TIMES)
    write_tum_trajectory(folder / "slowing.txt", TIMES, rotations, centers)
    return folder / "slowing.mp4", folder / "slowing.txt"


def _readers() -> list[str]:
    return ["pyav", "decord"] if _decord_available() else ["pyav"]


def _trimmed(video: Path, path: Path, first: int) -> Path:
    """``video`` remuxed to start at its frame ``first``, as a cut without re-encoding makes it: the frames
    before stay in the file, and the mp4's edit list discards them."""
    with av.open(str(video)) as source, av.open(str(path), "w") as target:
        stream = target.add_stream_from_template(source.streams.video[0])
        packets = [packet for packet in source.demux(source.streams.video[0]) if packet.dts is not None]
        start = sorted(packet.pts for packet in packets)[first]
        for packet in packets:
            packet.pts, packet.dts, packet.stream = packet.pts - start, packet.dts - start, stream
            target.mux(packet)
    return path


@pytest.mark.parametrize("reader", _readers())
def test_each_frame_has_the_time_it_is_shown_at(slowing_walk, reader):
    video, _ = slowing_walk
    indices = torch.arange(0, 90, 4)
    for scan in (None, 4, 1):  # before any scan, after one that skips frames, after one that decodes every frame
        with open_video(video, reader=reader) as source:
            if scan is not None:
                assert torch.equal(torch.cat([i for i, _ in source.iter_sampled(scan)]), torch.arange(0, 90, scan))
            times = source.frame_times(indices)
        assert times.dtype == torch.float64 and torch.allclose(times, TIMES[indices], atol=1e-3), scan


@pytest.mark.parametrize("reader", _readers())
def test_a_cut_keeps_the_times_of_the_frames_it_shows(slowing_walk, tmp_path, reader):
    """decord's own timestamps count the frames an edit list discards: the frames after them would be shifted."""
    video = _trimmed(slowing_walk[0], tmp_path / "cut.mp4", 30)
    with open_video(video, reader=reader) as source:
        times = source.frame_times(torch.arange(0, 60, 3))
    assert torch.allclose(times, TIMES[30::3] - TIMES[30], atol=1e-3)


@pytest.mark.parametrize("reader", _readers())
def test_files_count_the_frames_they_show(walk_frames, slowing_walk, tmp_path, reader):
    """Matroska states no count, and one estimated from its duration at the declared rate was 155 for the 45
    frames here; a cut mp4 states the frames its edit list discards too (90 for the 60 it shows). Counted by
    their packets, the uniform fallback finds its frames in both, at their times."""
    matroska, written = tmp_path / "slowing.mkv", TIMES[::2]  # every other frame: 15, then 6 frames a second
    write_video(walk_frames[0][::2], matroska, fps=30, times=written)
    cut, shown = _trimmed(slowing_walk[0], tmp_path / "cut.mp4", 30), TIMES[30:] - TIMES[30]
    for video, times, count in ((matroska, written, 45), (cut, shown, 60)):
        with open_video(video, reader=reader) as source:
            assert source.info.num_frames == count, video.name
        frames = uniform_frames(video, 4, "Where am I?", bounds=(2.0, 4.0), reader=reader)
        at = times[frames.keyframe_indices]
        assert bool(((at >= 2.0) & (at <= 4.0)).all()) and torch.allclose(frames.keyframe_times, at, atol=1e-3)
        assert torch.allclose(keyframe_times(frames), at, atol=1e-3)
        with open_video(video, reader=reader) as source:
            assert torch.equal(frames.keyframes, source.read(frames.keyframe_indices))


@pytest.mark.parametrize("reader", _readers())
def test_a_constant_rate_and_tensors_count_frames_at_the_rate(walk_video, walk_frames, tmp_path, reader):
    """Exactly frame / fps: pts in a time base of 1/15360 s or in Matroska's milliseconds put frames a last bit
    or half a millisecond off it, and a frame that lies on a bound would change sides."""
    indices = torch.arange(0, 90, 3)
    matroska = tmp_path / "walk.mkv"
    write_video(walk_frames[0], matroska, fps=30)
    for video in (walk_video, matroska):
        with open_video(video, reader=reader) as source:
            assert torch.equal(source.frame_times(indices), indices.double() / 30), video.name
    with open_video(walk_frames[0], fps=12.5) as source:
        assert torch.equal(source.frame_times(indices), indices.double() / 12.5)
    with open_video(walk_frames[0]) as source, pytest.raises(InputError, match="frame index 90"):
        source.frame_times(torch.tensor([0, 90]))


def test_known_poses_and_bounds_go_by_the_shown_times(built_detector, slowing_walk, walk_frames):
    """Matched by frame number over the container's mean rate (17.4 a second) the TUM poses would miss the frames
    after the slowdown by up to a second; by the frames' own times every one is found."""
    video, tum = slowing_walk
    _, rotations, centers = walk_frames
    seetrek = SeeTrek(interval=4, keyframes=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no pose is missing
        analysis = seetrek.analyze(video, poses=tum)
    frames = analysis.frame_indices
    assert torch.allclose(analysis.frame_times, TIMES[frames], atol=1e-3)
    truth = centers[frames] - centers[0]
    assert torch.allclose(analysis.positions.double(), (rotations[0].T @ truth.T).T, atol=1e-4)
    # bounds in seconds: after the slowdown the sampled frames are a third of a second apart, six of them here
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # enough frames inside, no fallback to the whole video
        result = seetrek.encode(video, analysis, "Where am I?", bounds=(2.0, 4.0))
    shown = TIMES[result.keyframe_indices]
    assert bool(((shown >= 2.0) & (shown <= 4.0)).all())
    assert torch.allclose(keyframe_times(result), shown, atol=1e-3)
    restored = type(analysis).from_dict(analysis.to_dict())
    assert torch.equal(restored.frame_times, analysis.frame_times)


def test_qwen3_vl_writes_the_keyframes_own_times_at_a_variable_rate(built_detector, slowing_walk):
    """Its ``<t seconds>`` are frames_indices / fps: on the metadata's millisecond clock they are the shown
    times, not frame numbers over the mean rate (over a second off after the slowdown)."""
    pytest.importorskip("transformers")
    from tiny_hf import build

    from seetrek_torch.encoding.presets import config_from_preset
    from seetrek_torch.hf import SeeTrekProcessor

    processor, _ = build("qwen3_vl")
    wrapped = SeeTrekProcessor(processor, SeeTrek(config_from_preset("qwen3_vl", keyframes=4, interval=4,
                                                                       detector_size=320)))
    video, _ = slowing_walk
    result = wrapped.encode(video)
    text = wrapped.tokenizer.decode(wrapped([result], ["Where am I?"])["input_ids"][0])
    written = re.findall(r"<(\d+\.\d) seconds>", text)
    assert written == [f"{t:.1f}" for t in TIMES[result.keyframe_indices].tolist()]
    at_mean_rate = [f"{t:.1f}" for t in (result.keyframe_indices.double() / result.analysis.fps).tolist()]
    assert written != at_mean_rate
