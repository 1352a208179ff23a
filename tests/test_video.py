"""Tests of video reading: sampling, random access, frame counts, backends and bad inputs."""

import math
import warnings

import av
import numpy as np
import pytest
import torch

from seetrek_torch.errors import InputError, VideoReadError
from seetrek_torch.video.grey import grey_frames
from seetrek_torch.testing import render_room, smooth_path, write_video
from seetrek_torch.video import VideoSource, open_video
from seetrek_torch.video import pyav_reader
from seetrek_torch.video.decord_reader import DecordVideo
from seetrek_torch.video.packets import pts_in_decode_order
from seetrek_torch.video.pyav_reader import PyAVVideo

NUM_FRAMES, HEIGHT, WIDTH = 40, 120, 160
READERS = ("auto", "pyav", "decord")


@pytest.fixture(scope="module")
def frames() -> torch.Tensor:
    """40 distinct views: one lap around the room, 9 degrees of turn per frame."""
    focal = 0.5 * WIDTH / math.tan(math.radians(30.0))
    intrinsics = torch.tensor([[focal, 0.0, WIDTH / 2], [0.0, focal, HEIGHT / 2], [0.0, 0.0, 1.0]])
    rotations, centers = smooth_path(NUM_FRAMES)
    return render_room(rotations, centers, intrinsics, (HEIGHT, WIDTH))


@pytest.fixture(scope="module")
def clip(frames, tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    write_video(frames, path, crf=12, options={"g": "10"})
    return path


def scan(source: VideoSource, interval: int, chunk_size: int = 8):
    chunks = list(source.iter_sampled(interval, chunk_size))
    assert all(len(indices) == len(batch) <= chunk_size for indices, batch in chunks)
    return torch.cat([indices for indices, _ in chunks]), torch.cat([batch for _, batch in chunks])


def assert_same_views(decoded: torch.Tensor, rendered: torch.Tensor, indices: torch.Tensor):
    """Each decoded frame is close to its rendered frame and clearly farther from every other one."""
    distances = (decoded.float()[:, None] - rendered.float()[None]).abs().mean((2, 3, 4))  # (K, T)
    assert torch.equal(distances.argmin(1), indices)
    assert distances[torch.arange(len(indices)), indices].max() < 6


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("interval", [4, 3])
def test_sampled_indices_and_content(clip, frames, reader, interval):
    with open_video(clip, reader=reader) as source:
        assert source.info.num_frames == NUM_FRAMES
        assert source.info.size == (HEIGHT, WIDTH) and source.info.fps == 30.0
        assert source.info.name == "clip.mp4"
        indices, decoded = scan(source, interval, chunk_size=3)
    assert torch.equal(indices, torch.arange(0, NUM_FRAMES, interval))
    assert decoded.dtype == torch.uint8 and decoded.shape == (len(indices), 3, HEIGHT, WIDTH)
    assert_same_views(decoded, frames, indices)


def test_one_decoder_thread_decodes_the_same_frames(clip):
    with open_video(clip, reader="pyav") as source:
        _, threaded = scan(source, 4)
    with open_video(clip, reader="pyav", decoder_threads=1) as source:
        indices, single = scan(source, 4)
        assert torch.equal(source.read([9, 2]), source.read([9, 2]))
    assert torch.equal(single, threaded) and len(indices) == len(threaded)
    with pytest.raises(InputError, match="decoder_threads"):
        open_video(clip, decoder_threads=0)


@pytest.mark.parametrize("reader", READERS)
def test_read_by_index_equals_scanned_frames(clip, reader):
    with open_video(clip, reader=reader) as source:
        before = source.read([37, 5, 20, 5])  # before any scan
        indices, decoded = scan(source, 5)
        after = source.read(torch.tensor([35, 5, 20, 0]))
        by_index = dict(zip(indices.tolist(), decoded))
    assert torch.equal(after, torch.stack([by_index[i] for i in (35, 5, 20, 0)]))
    assert torch.equal(before[1:3], after[1:3]) and torch.equal(before[1], before[3])
    assert before.shape == (4, 3, HEIGHT, WIDTH)


def test_reads_decode_whole_gops_in_parallel_and_equal_one_decoder_and_decord(clip):
    wanted = [37, 2, 15, 31, 8, 22, 15, 3]
    with open_video(clip) as source:
        parallel = source.read(wanted)  # before a scan: the GOPs come from demuxing
        unique = sorted(set(wanted))
        groups = source._groups(unique, 2)
        gop_of = source._keyframe_before()
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # one decoder per torch thread, as in a DataLoader worker
        try:
            assert source._groups(unique, torch.get_num_threads()) == [unique]
            single = source.read(wanted)
        finally:
            torch.set_num_threads(threads)
    assert len(groups) == 2 and sorted(sum(groups, [])) == unique
    assert not {gop_of[i] for i in groups[0]} & {gop_of[i] for i in groups[1]}  # no GOP decoded twice
    loads = [sum(max(i for i in group if gop_of[i] == gop) - gop + 1 for gop in {gop_of[i] for i in group})
             for group in groups]
    assert max(loads) - min(loads) <= 10  # balanced to within one GOP of 10 frames
    with open_video(clip, reader="decord") as source:
        decord = source.read(wanted)
    assert torch.equal(parallel, single) and torch.equal(parallel, decord)


def test_read_rejects_bad_indices(clip):
    with open_video(clip) as source:
        for bad in ([NUM_FRAMES], [-1], torch.tensor([1.0]), ["3"]):
            with pytest.raises(InputError, match="clip.mp4"):
                source.read(bad)
        assert source.read([]).shape == (0, 3, HEIGHT, WIDTH)
        with pytest.raises(InputError, match="interval"):
            next(source.iter_sampled(0))


def test_tensor_input(frames):
    source = open_video(frames, fps=10)
    assert (source.info.num_frames, source.info.fps, source.info.name) == (NUM_FRAMES, 10.0, "tensor")
    indices, sampled = scan(source, 4)
    assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 4))
    assert torch.equal(sampled, frames[::4])
    assert torch.equal(source.read([7, 2]), frames[[7, 2]])


@pytest.mark.parametrize("shape, dtype, message", [
    ((4, 1, 8, 8), torch.uint8, "grey"),
    ((4, 8, 8), torch.uint8, "grey"),
    ((4, 4, 8, 8), torch.uint8, "RGBA"),
    ((4, 3, 8, 8), torch.float32, "uint8"),
    ((2, 4, 3, 8, 8), torch.uint8, "4 dimensions"),
    ((0, 3, 8, 8), torch.uint8, "no frames"),
])
def test_bad_tensors(shape, dtype, message):
    with pytest.raises(InputError, match=message):
        open_video(torch.zeros(shape, dtype=dtype))


def test_bad_paths(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    noise = tmp_path / "noise.mp4"
    noise.write_bytes(torch.randint(0, 256, (20000,), generator=torch.Generator().manual_seed(0),
                                    dtype=torch.uint8).numpy().tobytes())
    cases = [(tmp_path / "missing.mp4", "no such file"), (tmp_path, "without images.*2 video file"), (empty, "empty"),
             (noise, "cannot be read")]
    for path, message in cases:
        for reader in READERS:
            with pytest.raises(VideoReadError, match=message) as caught:
                open_video(path, reader=reader)
            assert str(path) in str(caught.value)
    with pytest.raises(InputError, match="reader"):
        open_video(empty, reader="opencv")


def test_files_without_frames(tmp_path):
    no_frames = tmp_path / "no_frames.mkv"
    with av.open(str(no_frames), "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 64, "yuv420p"
        container.start_encoding()
    audio = tmp_path / "audio.m4a"
    with av.open(str(audio), "w") as container:
        stream = container.add_stream("aac", rate=16000)
        samples = av.AudioFrame.from_ndarray(np.zeros((1, 1024), dtype=np.float32), format="fltp", layout="mono")
        samples.sample_rate = 16000
        for packet in [*stream.encode(samples), *stream.encode(None)]:
            container.mux(packet)
    for path in (no_frames, audio):
        for reader in READERS:
            with pytest.raises(VideoReadError, match=str(path)):
                open_video(path, reader=reader)
    with pytest.raises(VideoReadError, match="no video stream"):
        open_video(audio)


def decoded_frames(path, stream: int = 0) -> torch.Tensor:
    """uint8 ``(T, 3, H, W)``: every frame FFmpeg gives of the ``stream``-th video stream, through its packed RGB."""
    with av.open(str(path)) as container:
        shown = np.stack([frame.to_ndarray(format="rgb24") for frame in container.decode(video=stream)])
    return torch.from_numpy(shown).permute(0, 3, 1, 2)


def still_picture_stream(container, disposition: int = 0):
    """A one-frame MJPEG video stream added to ``container``, and the packets of its picture."""
    stream = container.add_stream("mjpeg", rate=1)
    stream.width, stream.height, stream.pix_fmt = 64, 48, "yuvj420p"
    stream.disposition = disposition
    picture = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 90, np.uint8), format="rgb24")
    return [*stream.encode(picture.reformat(format="yuvj420p")), *stream.encode(None)]


def remux(source_path, path, picture: bool = False) -> None:
    """Copy the video packets of ``source_path`` to ``path``, after a one-frame picture track flagged
    default if ``picture`` (FFmpeg's best stream then: the flag outranks the frame count)."""
    with av.open(str(source_path)) as source, av.open(str(path), "w") as container:
        still = still_picture_stream(container, av.stream.Disposition.default) if picture else []
        stream = container.add_stream_from_template(source.streams.video[0])  # all streams before any packet
        stream.disposition = 0
        container.mux(still)
        for packet in source.demux(source.streams.video[0]):
            if packet.size:
                packet.stream = stream
                container.mux(packet)


@pytest.mark.parametrize("suffix", [".mkv", ".mp4"])
@pytest.mark.parametrize("reader", READERS)
def test_a_still_track_ahead_of_the_video_is_passed_over(clip, reader, suffix, tmp_path):
    """A one-frame picture track first, flagged default: every reader gives the video players show, not
    the picture that FFmpeg ranks best (and that decord's own FFmpeg may pick)."""
    path = (tmp_path / "still_first").with_suffix(suffix)
    remux(clip, path, picture=True)
    with av.open(str(path)) as written:
        assert [stream.codec_context.name for stream in written.streams.video] == ["mjpeg", "h264"]
        assert written.streams.best("video").codec_context.name == "mjpeg"
    with open_video(path, reader=reader) as source, open_video(clip, reader="pyav") as plain:
        assert (source.info.num_frames, source.info.size) == (NUM_FRAMES, (HEIGHT, WIDTH))
        assert torch.equal(scan(source, 4)[1], scan(plain, 4)[1])
        assert torch.equal(source.read([9, 30]), plain.read([9, 30]))


@pytest.mark.parametrize("reader", READERS)
def test_of_two_videos_the_default_one_is_read_however_few_its_packets(frames, reader, tmp_path):
    """Two angles in Matroska: 160 frames at 120 fps, and the one flagged default, 10 frames at 1 fps, of
    which the first second of the file (the first 121 packets) holds one. FFmpeg's best is read, as players do."""
    path = tmp_path / "two_angles.mkv"
    with av.open(str(path), "w") as container:
        fast, slow = container.add_stream("libx264", rate=120), container.add_stream("libx264", rate=1)
        for stream, (height, width) in ((fast, (HEIGHT, WIDTH)), (slow, (48, 64))):
            stream.height, stream.width, stream.pix_fmt = height, width, "yuv420p"
            stream.options = {"bf": "0"}  # decode timestamps from 0: packets interleave by the time shown
        fast.disposition, slow.disposition = 0, av.stream.Disposition.default
        small = torch.nn.functional.interpolate(frames[::4].float(), size=(48, 64)).round().byte()
        for stream, clip_frames in ((fast, frames.repeat(4, 1, 1, 1)), (slow, small)):
            for image in clip_frames.permute(0, 2, 3, 1).numpy():
                container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")))
            container.mux(stream.encode(None))
    with av.open(str(path)) as written:
        assert written.streams.best("video").index == 1
    with open_video(path, reader=reader) as source:
        assert (source.info.num_frames, source.info.size) == (10, (48, 64))
        assert torch.equal(source.read([3]), decoded_frames(path, stream=1)[[3]])


def test_a_song_with_cover_art_is_not_a_video(tmp_path):
    """An mp3 whose only picture is its cover art (ID3's APIC, a video stream to FFmpeg): no reader takes
    the picture for a one-frame video."""
    path = tmp_path / "song.mp3"
    with av.open(str(path), "w") as container:
        audio = container.add_stream("libmp3lame", rate=16000)
        audio.layout = "mono"
        container.mux(still_picture_stream(container, av.stream.Disposition.attached_pic))
        silence = av.AudioFrame.from_ndarray(np.zeros((1, 16000), np.float32), format="fltp", layout="mono")
        silence.sample_rate = 16000
        for packet in [*audio.encode(silence), *audio.encode(None)]:
            container.mux(packet)
    with av.open(str(path)) as written:
        assert [stream.disposition for stream in written.streams.video] == [av.stream.Disposition.attached_pic]
    for reader in READERS:
        with pytest.raises(VideoReadError, match="only cover art") as caught:
            open_video(path, reader=reader)
        assert str(path) in str(caught.value)




@pytest.mark.parametrize("reader", READERS)
def test_transport_streams_give_the_frames_shown(frames, reader, tmp_path):
    """MPEG-TS, whose first group of pictures decord skips (repeating the last frame in its place)."""
    path = tmp_path / "clip.ts"
    write_video(frames, path, crf=12, options={"g": "12", "bf": "2"})
    shown = decoded_frames(path)
    with open_video(path, reader=reader) as source:
        wanted = [0, 5, NUM_FRAMES - 1]
        assert source.info.num_frames == NUM_FRAMES and torch.equal(source.read(wanted), shown[wanted])
        indices, decoded = scan(source, 3)
        assert torch.equal(decoded, shown[indices])


@pytest.mark.parametrize("suffix", [".ts", ".mkv"])
@pytest.mark.parametrize("reader", READERS)
def test_a_stream_cut_between_keyframes_counts_and_reads_the_frames_shown(frames, reader, suffix, tmp_path):
    """A recording that starts inside a group of pictures (MPEG-TS cut on a transport packet's boundary,
    and its packets remuxed to Matroska): FFmpeg drops the first frames, whose references are missing.
    Before any scan, the count and reads by index are of the frames shown (the packets counted them too:
    reads landed on later frames, and decord's scan repeated the last one)."""
    whole = tmp_path / "whole.ts"
    write_video(frames, whole, crf=12, options={"g": "12", "bf": "2"})
    data = whole.read_bytes()
    cut = tmp_path / "cut.ts"
    cut.write_bytes(data[len(data) // 3 // 188 * 188:])
    if suffix == ".mkv":
        remux(cut, tmp_path / "cut.mkv")
        cut = tmp_path / "cut.mkv"
    shown = decoded_frames(cut)
    with av.open(str(cut)) as container:
        assert sum(1 for packet in container.demux(video=0) if packet.size) > len(shown)  # frames were dropped
    with open_video(cut, reader=reader) as source:
        assert source.info.num_frames == len(shown)
        wanted = [0, 5, len(shown) - 1]
        assert torch.equal(source.read(wanted), shown[wanted])  # before any scan
        indices, decoded = scan(source, 3)
        assert torch.equal(decoded, shown[indices]) and source.info.num_frames == len(shown)


def test_av1_falls_back_to_pyav(frames, tmp_path):
    path = tmp_path / "clip_av1.mkv"
    write_video(frames, path, codec="libsvtav1", crf=20)
    with pytest.raises(VideoReadError, match="by decord .*reader='auto'"):  # decord 0.6 bundles no AV1 decoder
        open_video(path, reader="decord")
    with open_video(path) as source:
        indices, decoded = scan(source, 4)
        assert source.info.num_frames == NUM_FRAMES
        assert_same_views(decoded, frames, indices)
        assert torch.equal(source.read([8, 36]), decoded[[2, 9]])


def test_truncated_file_reports_the_decoded_count(frames, tmp_path):
    """Matroska states no frame count: its frames are counted by their packets, not estimated from the duration
    its header states (the whole file's, 2 * NUM_FRAMES frames)."""
    full = tmp_path / "full.mkv"
    write_video(torch.cat([frames, frames.flip(0)]), full, crf=30)
    data = full.read_bytes()
    truncated = tmp_path / "truncated.mkv"
    truncated.write_bytes(data[:len(data) // 2])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the decoder may warn about the cut-off packet
        with open_video(truncated) as source:
            claimed = source.info.num_frames
            indices, _ = scan(source, 4)
            decoded = source.info.num_frames
            assert 0 < decoded <= claimed < 2 * NUM_FRAMES and claimed - decoded <= 1
            assert indices[-1] <= decoded - 1 < indices[-1] + 4
            with pytest.raises(InputError, match="out of range"):
                source.read([decoded])
            assert source.read([decoded - 1]).shape == (1, 3, HEIGHT, WIDTH)


def decode_packed(path) -> torch.Tensor:
    """Every frame through FFmpeg's packed RGB, the conversion that reads must match."""
    with av.open(str(path)) as container:
        packed = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    return torch.from_numpy(np.stack(packed)).permute(0, 3, 1, 2)


@pytest.mark.parametrize("width, planar", [(160, True), (162, False)])
def test_frames_convert_through_planar_rgb_only_where_that_is_exact(tmp_path, width, planar):
    # FFmpeg's planar RGB drops the last columns of yuv420p frames 2-8 pixels past a multiple of 16 wide
    noise = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (5, 3, 48, width), dtype=np.uint8))
    path = tmp_path / f"noise_{width}.mkv"
    write_video(noise, path, crf=18)
    with open_video(path) as source:
        assert (source._planar_kind is not None) is planar
        _, decoded = scan(source, 1)
        read = source.read([4, 1])
    expected = decode_packed(path)
    assert torch.equal(decoded, expected) and torch.equal(read, expected[[4, 1]])


def test_frames_deeper_than_8_bits_take_the_exact_packed_path(tmp_path):
    # odd-sized 10-bit 4:2:0 converts to planar RGB +-1 apart from packed; random bytes, mostly out of the
    # 10-bit range, would clip both ways to the same pixels and pass a probe
    path = tmp_path / "ten_bit.mkv"
    noise = np.random.default_rng(1).integers(0, 256, (3, 49, 161, 3), dtype=np.uint8)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("ffv1", rate=10)
        stream.width, stream.height, stream.pix_fmt = 161, 49, "yuv420p10le"
        for image in noise:
            frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format="yuv420p10le")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    with open_video(path) as source:
        assert source._planar_kind is None
        read = source.read([2, 0])
    assert torch.equal(read, decode_packed(path)[[2, 0]])


def non_reference_frames(path) -> int:
    """Frames FFmpeg leaves out of a decode told to skip non-reference frames."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.codec_context.skip_frame = "NONREF"
        return stream.frames - sum(1 for _ in container.decode(stream))


@pytest.mark.parametrize("threads", [1, None])
@pytest.mark.parametrize("interval", [4, 3])
def test_scans_skipping_unsampled_non_reference_frames_decode_the_same_frames(clip, threads, interval):
    assert non_reference_frames(clip) >= 4  # B-frames: there is something to skip
    expected = decode_packed(clip)
    with open_video(clip, reader="pyav", decoder_threads=threads) as source:
        indices, decoded = scan(source, interval, chunk_size=3)
        assert source.info.num_frames == NUM_FRAMES  # frames skipped on purpose count as decoded
        assert torch.equal(source.read([37, 2]), expected[[37, 2]])
    assert torch.equal(indices, torch.arange(0, NUM_FRAMES, interval))
    assert torch.equal(decoded, expected[::interval])


def test_a_frame_of_unknown_pts_turns_the_scan_to_decoding_every_frame(clip):
    expected = decode_packed(clip)
    with open_video(clip, reader="pyav") as source:
        assert source._timestamps_identify_frames()
        source._timestamps[20] += 1  # frame 20's pts is no longer among the packets'
        with pytest.warns(UserWarning, match="timestamp is not among its packets"):
            indices, decoded = scan(source, 4)
        assert source.info.num_frames == NUM_FRAMES
    assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 4))
    assert torch.equal(decoded, expected[::4])


def test_reads_fall_back_to_decoding_from_the_start_where_seeks_pass_their_keyframe(frames, tmp_path):
    # MPEG-TS seeks land by byte position: with open GOPs and B-frames they can pass the keyframe asked for
    path = tmp_path / "open_gop.ts"
    options = {"bf": "3", "g": "10", "x264-params": "open-gop=1:keyint=10:min-keyint=3"}
    write_video(frames, path, crf=12, options=options)
    expected = decode_packed(path)
    wanted = [31, 5, 22, 38]
    with open_video(path) as fresh:
        assert torch.equal(fresh.read(wanted), expected[wanted])  # no scan first: demuxed timestamps
    with open_video(path) as source:
        _, decoded = scan(source, 1)
        assert torch.equal(decoded, expected)
        assert torch.equal(source.read(wanted), expected[wanted])
        assert not source._seeks_land
        assert torch.equal(source.read([7]), expected[[7]])


def grey_scan(source: VideoSource, interval: int, size: tuple[int, int], chunk_size: int = 3):
    chunks = list(source.iter_sampled_with_grey(interval, size, chunk_size))
    assert all(len(indices) == len(rgb) == len(grey) <= chunk_size for indices, rgb, grey in chunks)
    return tuple(torch.cat(part) for part in zip(*chunks))


@pytest.mark.parametrize("reader", READERS)
def test_grey_stream_is_the_luma_of_the_same_frames(clip, reader):
    size = (90, 120)
    with open_video(clip, reader=reader) as source:
        indices, rgb, grey = grey_scan(source, 4, size)
        expected_indices, expected_rgb = scan(source, 4)
        from_ffmpeg = getattr(source, "_grey_faithful", {})
    assert torch.equal(indices, expected_indices) and torch.equal(rgb, expected_rgb)
    assert grey.dtype == torch.float32 and grey.shape == (len(indices), 1, *size)
    assert 0 <= grey.min() and grey.max() <= 1
    luma = grey_frames(rgb, size)
    if reader == "decord":  # frames of other readers are made grey in torch
        assert torch.equal(grey, luma)
    else:  # FFmpeg's, ~1 grey level from the luma of its RGB
        assert list(from_ffmpeg.values()) == [True]
        assert (grey - luma).abs().mean() < 0.01 and not torch.equal(grey, luma)


def test_grey_stream_of_a_tensor_is_its_luma(frames):
    with open_video(frames[:9]) as source:
        indices, rgb, grey = grey_scan(source, 2, (60, 80))
    assert torch.equal(indices, torch.arange(0, 9, 2)) and torch.equal(rgb, frames[:9:2])
    assert torch.equal(grey, grey_frames(frames[:9:2], (60, 80)))


def test_grey_falls_back_to_torch_where_ffmpeg_loses_columns(clip, monkeypatch):
    # a defect like FFmpeg's planar RGB at some widths: the grey's last columns come out black
    def losing_columns(*args):
        grey = decoder_grey(*args)
        grey[..., -4:] = 0
        return grey

    decoder_grey = pyav_reader._decoder_grey
    monkeypatch.setattr(pyav_reader, "_decoder_grey", losing_columns)
    with open_video(clip, reader="pyav") as source:
        _, rgb, grey = grey_scan(source, 4, (HEIGHT, WIDTH))
        assert source._grey_faithful == {("yuv420p", 2, 0, (HEIGHT, WIDTH)): False}
    assert torch.equal(grey, grey_frames(rgb, (HEIGHT, WIDTH)))


@pytest.mark.parametrize("size", [(0, 10), (10,), [10, 10], (10.0, 10), None])
def test_grey_stream_rejects_bad_sizes(clip, size):
    with open_video(clip) as source, pytest.raises(InputError, match="grey_size"):
        next(source.iter_sampled_with_grey(4, size))


def test_frames_of_another_size_are_rescaled_and_made_grey_in_torch(frames, tmp_path):
    # MPEG-TS segments of two sizes, one after the other: the stream changes resolution at frame 20
    small = torch.nn.functional.interpolate(frames[20:].float(), size=(HEIGHT // 2, WIDTH // 2)).round().byte()
    write_video(frames[:20], tmp_path / "large.ts")
    write_video(small, tmp_path / "small.ts")
    path = tmp_path / "both.ts"
    path.write_bytes((tmp_path / "large.ts").read_bytes() + (tmp_path / "small.ts").read_bytes())
    with open_video(path) as source:
        indices, rgb, grey = grey_scan(source, 4, (90, 120))
    assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 4)) and rgb.shape[-2:] == (HEIGHT, WIDTH)
    same = [torch.equal(ours, theirs) for ours, theirs in zip(grey, grey_frames(rgb, (90, 120)))]
    assert same == [index >= 20 for index in indices.tolist()]


def with_decode_timestamps_as_pts(source, path) -> None:
    """Remux ``source`` with every packet's pts set to its dts (both from 0): B-frames stored with pts in
    decode order, as some muxers write them (OpenCV's sample box.mp4). The frames are the same bitstream."""
    with av.open(str(source)) as original, av.open(str(path), "w") as remuxed:
        stream = remuxed.add_stream_from_template(original.streams.video[0])
        first = None
        for packet in original.demux(original.streams.video[0]):
            if packet.dts is None:  # the demuxer's empty packet at the end
                continue
            first = packet.dts if first is None else first
            packet.pts = packet.dts = packet.dts - first
            packet.stream = stream
            remuxed.mux(packet)


@pytest.fixture(scope="module")
def decode_timestamps_clip(clip, tmp_path_factory):
    path = tmp_path_factory.mktemp("decode_timestamps") / "pts_equal_dts.mp4"
    with_decode_timestamps_as_pts(clip, path)
    return path


@pytest.mark.parametrize("reader", READERS)
def test_b_frames_with_decode_timestamps_as_pts_come_out_in_the_order_shown(clip, decode_timestamps_clip, reader):
    path = decode_timestamps_clip
    expected = decode_packed(path)  # every frame in FFmpeg's output order, as players show them
    assert torch.equal(expected, decode_packed(clip))
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert all(packet.pts == packet.dts for packet in container.demux(stream) if packet.size)
    with av.open(str(path)) as container:
        shown = [frame.pts for frame in container.decode(video=0)]
    assert shown != sorted(shown) and len(set(shown)) == NUM_FRAMES  # pts ranks are not the frames' places
    with open_video(clip) as plain:
        assert plain._timestamps_identify_frames()  # well-formed B-frames: pts sorted from the packets
    wanted = [37, 5, 22, 5, 2, 39]
    with open_video(path, reader=reader) as source:
        assert isinstance(source, PyAVVideo)  # decord's reads by index land off, see below
        assert not source._timestamps_identify_frames()
        assert torch.equal(source.read(wanted), expected[wanted])  # before a scan: from the start
        for interval in (4, 3):  # every frame counted, then the pts each frame carried in that scan
            indices, decoded = scan(source, interval, chunk_size=3)
            assert torch.equal(indices, torch.arange(0, NUM_FRAMES, interval))
            assert torch.equal(decoded, expected[::interval]) and source.info.num_frames == NUM_FRAMES
        assert source._timestamps == shown
        indices, rgb, grey = grey_scan(source, 4, (60, 80))
        assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 4)) and torch.equal(rgb, expected[::4])
        assert (grey - grey_frames(rgb, (60, 80))).abs().mean() < 0.01
        assert torch.equal(source.read(wanted), expected[wanted])  # after a scan: seeking
    with open_video(path) as source:
        indices, rgb, grey = grey_scan(source, 4, (60, 80))  # the grey scan as a file's first
        assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 4)) and torch.equal(rgb, expected[::4])
    if reader == "decord":  # decord 0.6 itself decodes scans in order, but lands a frame off in reads
        import decord
        batch = decord.VideoReader(str(path), ctx=decord.cpu(0)).get_batch(wanted).asnumpy()
        assert not torch.equal(torch.from_numpy(batch).permute(0, 3, 1, 2), expected[wanted])


def test_a_stream_that_may_reorder_but_used_no_b_frames_keeps_the_fast_paths(frames, tmp_path):
    # x264 with B-frames allowed (has_b_frames > 0) that chose none: pts that never decrease are right there
    path = tmp_path / "no_b_frames.mp4"
    write_video(frames, path, crf=12, options={"bf": "3", "g": "10", "x264-params": "b-bias=-100"})
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.has_b_frames
        pts = [packet.pts for packet in container.demux(stream) if packet.size]
    with av.open(str(path)) as container:
        types = {int(frame.pict_type) for frame in container.decode(video=0)}
    assert pts == sorted(pts) and pts_in_decode_order(True, pts) and types == {1, 2}  # I and P only
    expected = decode_packed(path)
    wanted = [37, 5, 22, 5, 2, 39]
    with open_video(path) as source:
        assert source._timestamps_identify_frames() and source._seekable()
        assert torch.equal(source.read(wanted), expected[wanted])
        indices, decoded = scan(source, 4)
        assert torch.equal(indices, torch.arange(0, NUM_FRAMES, 4)) and torch.equal(decoded, expected[::4])
    with open_video(path, reader="decord") as source:
        assert isinstance(source, DecordVideo)
        assert torch.equal(source.read(wanted), expected[wanted])


def with_pts_swapped_in_pairs(source, path) -> None:
    """Remux ``source`` with the pts of the frames shown 3rd and 4th of every 5 swapped: the decoder gives
    pts out of order (..., 3, 5, 4, ...) on a stream whose packets' pts decrease as with true B-frames,
    as FFmpeg decodes OpenCV's Megamind.avi (DivX packed B-frames, 1, 2, 3, 5, 4, 6, 8, 7, ...)."""
    with av.open(str(source)) as original:
        packets = [packet for packet in original.demux(original.streams.video[0]) if packet.size]
        shown = sorted(packet.pts for packet in packets)
        swapped = {pts: pts for pts in shown}
        for place in range(3, len(shown) - 1, 5):
            swapped[shown[place]], swapped[shown[place + 1]] = shown[place + 1], shown[place]
        with av.open(str(path), "w") as remuxed:
            stream = remuxed.add_stream_from_template(original.streams.video[0])
            step = shown[1] - shown[0]
            for packet in packets:  # decode timestamps a frame earlier keep every pts at or past its dts
                packet.pts, packet.dts = swapped[packet.pts], packet.dts - step
                packet.stream = stream
                remuxed.mux(packet)


def test_decoder_pts_out_of_order_are_read_and_scanned_in_the_order_shown(clip, frames, tmp_path):
    path = tmp_path / "swapped.mkv"
    with_pts_swapped_in_pairs(clip, path)
    with av.open(str(path)) as container:
        pts = [packet.pts for packet in container.demux(video=0) if packet.size]
    with av.open(str(path)) as container:
        shown = [frame.pts for frame in container.decode(video=0)]
    assert pts != sorted(pts) and shown != sorted(shown) and len(set(shown)) == NUM_FRAMES
    assert not pts_in_decode_order(True, pts)  # packets' pts look like true ones
    expected = decode_packed(path)
    assert torch.equal(expected, decode_packed(clip))
    wanted = list(range(30))
    with open_video(path) as source:
        assert source._timestamps_identify_frames()  # the ranks of the packets' pts, until a read shows them off
        assert torch.equal(source.read(wanted), expected[wanted])
        assert not source._timestamps_identify_frames()
    for first in (4, 1):
        with open_video(path) as source:
            for interval in (first, 3, 4):  # the first scan finds the pts out of order and counts every frame
                with warnings.catch_warnings():
                    warnings.simplefilter("error")
                    indices, decoded = scan(source, interval, chunk_size=3)
                assert torch.equal(indices, torch.arange(0, NUM_FRAMES, interval))
                assert torch.equal(decoded, expected[::interval]) and source.info.num_frames == NUM_FRAMES
            assert source._timestamps == shown
            assert torch.equal(source.read([37, 4, 3, 23, 24, 4]), expected[[37, 4, 3, 23, 24, 4]])
