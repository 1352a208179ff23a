"""Frames as a player shows them: display-matrix turns and mirrors, and anamorphic pixels, for every reader.

The references are FFmpeg's own: each file's frames decoded by plain PyAV (which applies neither the display
matrix nor the sample aspect ratio), then turned by FFmpeg's ``transpose``/``hflip``/``vflip`` filters as the
``ffmpeg`` command's autorotation picks them (:func:`autorotate_filters`) and stretched by its ``scale``
filter; the quarter and half turns are also checked against OpenCV's own autorotation.
"""

import json
import math
from fractions import Fraction
from importlib.util import find_spec

import av
import cv2
import numpy as np
import pytest
import torch

from conftest import SAMPLE
from seetrek_torch import SeeTrek
from seetrek_torch.video.grey import grey_frames
from seetrek_torch.testing import read_tum_trajectory
from seetrek_torch.video import open_video
from seetrek_torch.video.decord_reader import DecordVideo

NUM_FRAMES, HEIGHT, WIDTH = 12, 72, 96  # as stored
ONE = 1 << 16  # 1.0 in the display matrix's 16.16 fixed point
READERS = ("pyav", "auto", pytest.param("decord", marks=pytest.mark.skipif(
    find_spec("decord") is None, reason="decord is not installed")))

# Display matrices as an mp4's tkhd holds them (a b u / c d v / x y w, FFmpeg's layout): a stored pixel
# (p, q) is shown at (a p + c q + x, b p + d q + y). The first is what a phone held upright writes.
MATRICES = {
    "turn 90 clockwise": (0, ONE, 0, -ONE, 0, 0, HEIGHT * ONE, 0, 1 << 30),
    "turn 180": (-ONE, 0, 0, 0, -ONE, 0, WIDTH * ONE, HEIGHT * ONE, 1 << 30),
    "turn 270 clockwise": (0, -ONE, 0, ONE, 0, 0, 0, WIDTH * ONE, 1 << 30),
    "mirror left-right": (-ONE, 0, 0, 0, ONE, 0, WIDTH * ONE, 0, 1 << 30),
    "mirror top-bottom": (ONE, 0, 0, 0, -ONE, 0, 0, HEIGHT * ONE, 1 << 30),
    "transpose": (0, ONE, 0, ONE, 0, 0, 0, 0, 1 << 30),
    "anti-transpose": (0, -ONE, 0, -ONE, 0, 0, HEIGHT * ONE, WIDTH * ONE, 1 << 30),
}
INTRINSICS = json.loads((SAMPLE.parent / "room_intrinsics.json").read_text())
QUARTER_TURNS = ("turn 90 clockwise", "turn 270 clockwise", "transpose", "anti-transpose")


def autorotate_filters(rotation: int, matrix: list[int]) -> list[tuple[str, str | None]]:
    """The filters the ``ffmpeg`` command inserts to show a frame upright (its autorotation, fftools/ffmpeg_filter.c).

    ``rotation``: ``av_display_rotation_get`` rounded, as PyAV's ``frame.rotation`` gives it (counter-clockwise).
    """
    theta = -rotation % 360  # fftools' get_rotation: clockwise degrees in [0, 360)
    if theta == 90:
        return [("transpose", "cclock_flip" if matrix[3] > 0 else "clock")]
    if theta == 180:
        return [("hflip", None)] * (matrix[0] < 0) + [("vflip", None)] * (matrix[4] < 0)
    if theta == 270:
        return [("transpose", "clock_flip" if matrix[3] < 0 else "cclock")]
    return [("vflip", None)] if matrix[4] < 0 else []


def downscaled(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    resized = torch.nn.functional.interpolate(frames.float(), size=size, mode="bilinear", antialias=True)
    return resized.round_().byte()


@pytest.fixture(scope="module")
def sample() -> torch.Tensor:
    """The sample video's first 28 frames, uint8 (28, 3, 480, 640)."""
    with open_video(SAMPLE) as source:
        return source.read(range(28))


@pytest.fixture(scope="module")
def frames(sample) -> torch.Tensor:
    """Every other frame of the sample at 96x72, uint8 (12, 3, 72, 96); nothing in them is symmetric."""
    return downscaled(sample[:2 * NUM_FRAMES:2], (HEIGHT, WIDTH))


def write_mp4(frames: torch.Tensor, path, matrix=None, sample_aspect=None):
    """H.264 mp4 with B-frames and GOPs of 4; the display matrix in its tkhd, the SAR in its pasp and SPS."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = frames.shape[3], frames.shape[2], "yuv420p"
        stream.options = {"crf": "12", "g": "4", "bf": "2"}
        if sample_aspect is not None:
            stream.codec_context.sample_aspect_ratio = sample_aspect
        if matrix is not None:
            stream.set_display_matrix(matrix)
        for image in frames.permute(0, 2, 3, 1).contiguous().numpy():
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())
    return path


def reference(path, size: tuple[int, int] | None = None) -> torch.Tensor:
    """uint8 (T, 3, H, W): every stored frame through FFmpeg's filters, scaled bilinearly to ``size`` (w, h)
    as stored, then turned as ``ffmpeg`` would."""
    shown = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            graph = av.filter.Graph()
            nodes = [graph.add_buffer(template=stream)]
            if size is not None:
                nodes.append(graph.add("scale", f"{size[0]}:{size[1]}:flags=bilinear"))
            side_data = frame.side_data.get("DISPLAYMATRIX")
            if side_data is not None:
                matrix = np.frombuffer(bytes(side_data), dtype=np.int32).tolist()
                nodes += [graph.add(name, argument) for name, argument in autorotate_filters(frame.rotation, matrix)]
            graph.link_nodes(*nodes, graph.add("buffersink")).configure()
            graph.push(frame)
            shown.append(graph.pull().to_ndarray(format="rgb24"))
    return torch.from_numpy(np.stack(shown)).permute(0, 3, 1, 2)


@pytest.fixture(scope="module", params=list(MATRICES))
def turned(request, frames, tmp_path_factory):
    """(name, path, reference frames) of a file shown turned or mirrored."""
    path = write_mp4(frames, tmp_path_factory.mktemp("turned") / "turned.mp4", MATRICES[request.param])
    return request.param, path, reference(path)


def grey_scan(source, interval, size):
    chunks = list(source.iter_sampled_with_grey(interval, size, chunk_size=3))
    return tuple(torch.cat(part) for part in zip(*chunks))


def assert_grey_of(grey: torch.Tensor, rgb: torch.Tensor, source):
    """The scan's grey is FFmpeg's (every check against its RGB passed) and within 0.01 on average of
    the torch grey of the turned RGB: FFmpeg's luma is ~1 grey level off the luma of its RGB, and its
    bilinear scaler is not torch's; a grey turned or mirrored otherwise than its RGB is 0.06-0.08 off here."""
    assert list(source._grey_faithful.values()) == [True]
    assert (grey - grey_frames(rgb, tuple(grey.shape[-2:]))).abs().mean() < 0.01


@pytest.mark.parametrize("reader", READERS)
def test_turned_frames_come_out_as_ffmpeg_shows_them(turned, reader):
    name, path, expected = turned
    shown = (WIDTH, HEIGHT) if name in QUARTER_TURNS else (HEIGHT, WIDTH)
    assert expected.shape[-2:] == shown
    with open_video(path, reader=reader) as source:
        assert source.info.size == shown and source.info.num_frames == NUM_FRAMES
        before = source.read([9, 2, 5])  # before a scan: GOPs from demuxing, read in parallel
        grey_size = (shown[0] * 2 // 3, shown[1] * 2 // 3)
        indices, rgb, grey = grey_scan(source, 3, grey_size)
        after = source.read([11, 0])
        assert_grey_of(grey, rgb, source)
    assert torch.equal(before, expected[[9, 2, 5]]) and torch.equal(after, expected[[11, 0]])
    assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 3)) and torch.equal(rgb, expected[::3])
    assert grey.shape == (4, 1, *grey_size)


@pytest.mark.parametrize("turned", ["turn 90 clockwise", "turn 180", "turn 270 clockwise"], indirect=True)
def test_turns_agree_with_opencv_autorotation(turned):
    """OpenCV turns by the display matrix's rotation alone (it ignores mirrors), through its own FFmpeg build."""
    _, path, expected = turned
    capture = cv2.VideoCapture(str(path))
    assert capture.get(cv2.CAP_PROP_ORIENTATION_AUTO)
    ok, bgr = capture.read()
    capture.release()
    assert ok
    with open_video(path) as source:
        ours = source.read([0])[0].float()
    opencv = torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1])).permute(2, 0, 1).float()
    assert ours.shape == opencv.shape and (ours - opencv).abs().mean() < 1.0  # their YUV to RGB, not ours
    assert (ours - expected[0].float()).abs().mean() < 1.0  # and FFmpeg's filters agree with OpenCV


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("matrix", [None, "turn 90 clockwise"])
def test_anamorphic_frames_are_stretched_to_square_pixels(frames, tmp_path, reader, matrix):
    """SAR 4:3, stored 72x72: shown 96 wide (72 x 4/3), stretched by FFmpeg's bilinear scaler like the grey."""
    square = downscaled(frames, (HEIGHT, HEIGHT))
    path = write_mp4(square, tmp_path / "anamorphic.mp4", MATRICES.get(matrix), Fraction(4, 3))
    shown = (WIDTH, HEIGHT) if matrix else (HEIGHT, WIDTH)
    with av.open(str(path)) as container:
        assert container.streams.video[0].sample_aspect_ratio == Fraction(4, 3)
    expected = reference(path, (WIDTH, HEIGHT))
    with open_video(path, reader=reader) as source:
        assert source.info.size == shown
        read = source.read([7, 1])
        indices, rgb, grey = grey_scan(source, 2, (shown[0] // 2, shown[1] // 2))
        assert_grey_of(grey, rgb, source)
        assert torch.equal(rgb[[0, 3]], source.read([0, 6]))
    assert read.shape == (2, 3, *shown) and torch.equal(indices, torch.arange(0, NUM_FRAMES, 2))
    # FFmpeg's scale filter converts to RGB after scaling, our reads while scaling: ~1.3 levels apart,
    # where frames left unstretched or stretched otherwise are over 10 apart
    assert (read.float() - expected[[7, 1]].float()).abs().mean() < 2.0
    assert (rgb.float() - expected[::2].float()).abs().mean() < 2.0


@pytest.mark.parametrize("reader", READERS)
def test_files_shown_as_stored_keep_their_path(frames, tmp_path, reader):
    """No display matrix, square pixels: nothing is turned or stretched, decord still reads."""
    path = write_mp4(frames, tmp_path / "plain.mp4", sample_aspect=Fraction(1))
    with open_video(path, reader=reader) as source:
        assert source.info.size == (HEIGHT, WIDTH)
        if reader == "decord":
            assert isinstance(source, DecordVideo)
        else:
            assert source._display is None and source._stretched_size == (HEIGHT, WIDTH)


def test_a_turn_between_quarter_turns_is_shown_at_the_nearest(frames, tmp_path):
    angle = math.radians(80.0)  # clockwise, as shown
    cos, sin = round(math.cos(angle) * ONE), round(math.sin(angle) * ONE)
    path = write_mp4(frames[:2], tmp_path / "tilted.mp4", (cos, sin, 0, -sin, cos, 0, 0, 0, 1 << 30))
    quarter = write_mp4(frames[:2], tmp_path / "quarter.mp4", MATRICES["turn 90 clockwise"])
    with pytest.warns(UserWarning, match="80.0 degrees clockwise"):
        source = open_video(path)
    with source, open_video(quarter) as upright:
        assert source.info.size == (WIDTH, HEIGHT)
        assert torch.equal(source.read([1]), upright.read([1]))


def test_pipeline_on_a_phone_video_held_upright(built_detector, sample, tmp_path):
    """End to end on the sample's first 28 frames at 320x240, stored turned and shown upright: keyframes,
    analysis and plots at the shown size, the keyframes the shown frames, and odometry on the shown frames
    with the shown intrinsics follows the true camera turned with them (0.15 degrees median per step; 2.2
    against the unturned camera)."""
    upright = (0, ONE, 0, -ONE, 0, 0, 240 * ONE, 0, 1 << 30)  # MATRICES' first, for 320x240
    path = write_mp4(downscaled(sample, (240, 320)), tmp_path / "portrait.mp4", upright)
    focal = INTRINSICS["fx"] / 2
    result = SeeTrek(keyframes=2, intrinsics=(focal, focal, 120.0, 160.0))(path)
    analysis = result.analysis
    assert analysis.size == (320, 240)
    assert result.keyframes.shape == (2, 3, 320, 240) and result.bev.shape == (3, 320, 240)
    with open_video(path) as source:
        shown = source.read(result.keyframe_indices)
    assert torch.equal(result.keyframes[:, :, 80:], shown[:, :, 80:])  # below the markers
    _, true_rotations, _ = read_tum_trajectory(SAMPLE.parent / "room_groundtruth.txt")
    # the shown camera's axes in the stored camera's frame: shown x = stored -y, shown y = stored x
    turn = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    truth = true_rotations[analysis.frame_indices].double() @ turn.double()
    ours = analysis.rotations.double()
    errors = []
    for step in range(1, len(analysis)):
        residual = (ours[step - 1].T @ ours[step]).T @ (truth[step - 1].T @ truth[step])
        errors.append(math.degrees(math.acos(min(1.0, (float(torch.trace(residual)) - 1) / 2))))
    assert analysis.step_ok.all() and torch.tensor(errors).median() < 0.6, errors


def test_an_implausible_sample_aspect_ratio_is_taken_as_square_with_a_warning(frames, tmp_path):
    """A stored ratio of 20:1 (x264 writes it; 255:1, which it refuses, would make a 640-wide frame 163,200 pixels
    wide); no real format has beyond 8:1."""
    path = write_mp4(frames[:2], tmp_path / "bogus.mp4", sample_aspect=Fraction(20, 1))
    with pytest.warns(UserWarning, match="implausible"):
        source = open_video(path)
    with source:
        assert source.info.size == (HEIGHT, WIDTH)
        assert source.read([1]).shape == (1, 3, HEIGHT, WIDTH)
