"""Tests of image sequences as videos: folders of frames and glob patterns (ScanNet, TUM, 7-Scenes layouts)."""

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from PIL import Image

from seetrek_torch.errors import InputError, VideoReadError
from seetrek_torch.geometry.intrinsics import default_intrinsics
from seetrek_torch.testing import render_room, smooth_path
from seetrek_torch.video import open_video
from seetrek_torch.video.grey import grey_frames

NUM_FRAMES, HEIGHT, WIDTH = 12, 60, 80


@pytest.fixture(scope="module")
def frames() -> torch.Tensor:
    """12 distinct views of the rendered room, uint8 (12, 3, 60, 80)."""
    rotations, centers = smooth_path(NUM_FRAMES)
    return render_room(rotations, centers, default_intrinsics(HEIGHT, WIDTH).float(), (HEIGHT, WIDTH))


def save(frame: torch.Tensor, path, **options) -> None:
    Image.fromarray(frame.permute(1, 2, 0).numpy()).save(path, **options)


def test_a_folder_is_read_in_the_order_of_its_numbers(frames, tmp_path):
    for index, frame in enumerate(frames):  # 0.png ... 11.png: sorted as text, 10 and 11 would come before 2
        save(frame, tmp_path / f"{index}.png")
    (tmp_path / "._0.png").write_bytes(b"\x00" * 64)  # macOS leaves such AppleDouble files beside copies
    (tmp_path / "notes.txt").write_text("not a frame")
    for reader in ("auto", "decord"):  # the reader is for files; images are read with Pillow
        with open_video(tmp_path, reader=reader) as source:
            info = source.info
            assert (info.num_frames, info.height, info.width, info.fps) == (NUM_FRAMES, HEIGHT, WIDTH, 30.0)
            assert torch.equal(source.read([11, 2, 10, 2]), frames[[11, 2, 10, 2]])
            scanned = list(source.iter_sampled_with_grey(3, (30, 40), chunk_size=3))
            assert [indices.tolist() for indices, _, _ in scanned] == [[0, 3, 6], [9]]
            assert torch.equal(torch.cat([rgb for _, rgb, _ in scanned]), frames[::3])
            assert torch.equal(torch.cat([grey for _, _, grey in scanned]), grey_frames(frames[::3], (30, 40)))
            assert source.frame_times([0, 1, 11]).tolist() == [0.0, 1 / 30, 11 / 30]
    with open_video(tmp_path, fps=15.0) as source:
        assert source.info.fps == 15.0 and source.frame_times([3]).tolist() == [0.2]
    with pytest.raises(InputError, match="fps"):
        open_video(tmp_path, fps=0.0)


@pytest.mark.parametrize("stems", [
    ["1305031102.175304", "1305031102.211214", "1305031102.243211", "1305031102.475318"],  # TUM RGB-D's rgb/
    ["41069021_3051.384", "41069021_3051.484", "41069021_3051.551", "41069021_3052.001"],  # ARKitScenes' lowres_wide/
])
def test_names_that_carry_seconds_give_order_and_times(frames, tmp_path, stems):
    written = [2, 0, 3, 1]  # written in another order than their times
    for place in written:
        save(frames[place], tmp_path / f"{stems[place]}.png")
    seconds = np.array([float(stem.split("_")[-1]) for stem in stems])
    with open_video(tmp_path) as source:
        assert torch.equal(source.read([0, 1, 2, 3]), frames[:4])
        times = source.frame_times([0, 1, 2, 3])
        assert times.dtype == torch.float64
        assert np.allclose(times.numpy(), seconds - seconds[0], atol=1e-9, rtol=0)
        assert source.info.fps == pytest.approx(3 / (seconds[-1] - seconds[0]))


def test_images_come_out_as_viewers_show_them(frames, tmp_path):
    turned = Image.Exif()
    turned[0x0112] = 6  # EXIF orientation 6: stored on its side, shown turned a quarter clockwise
    for index in range(3):
        save(frames[index], tmp_path / f"phone_{index}.png", exif=turned)
    with open_video(tmp_path) as source:
        assert source.info.size == (WIDTH, HEIGHT)
        assert torch.equal(source.read([1]), torch.rot90(frames[1:2], k=-1, dims=(2, 3)))
    deep = tmp_path / "deep"
    deep.mkdir()
    levels = np.array([[0, 257, 32767, 32768, 65535]], dtype=np.uint16).repeat(4, axis=0)
    Image.fromarray(levels).save(deep / "0.png")  # 16-bit grey: Pillow's own RGB conversion would clip it to 255
    Image.fromarray(np.full((4, 5, 4), 200, dtype=np.uint8), "RGBA").save(deep / "1.png")
    with open_video(deep) as source:
        grey, rgba = source.read([0, 1])
    assert grey[:, 0].tolist() == [[0, 1, 127, 128, 255]] * 3
    assert torch.equal(rgba, torch.full((3, 4, 5), 200, dtype=torch.uint8))


def depth(index: int) -> Image.Image:
    return Image.fromarray(np.full((HEIGHT, WIDTH), 1000 + index, dtype=np.uint16))  # 16-bit millimetres


def test_a_folder_of_several_kinds_is_narrowed_by_a_pattern(frames, tmp_path):
    seven_scenes, replica, tum_like = (tmp_path / name for name in ("seq-01", "replica", "rgbd"))
    for folder in (seven_scenes, replica, tum_like):
        folder.mkdir()
    for index in range(3):
        save(frames[index], seven_scenes / f"frame-{index:06d}.color.png")  # 7-Scenes: both kinds side by side
        depth(index).save(seven_scenes / f"frame-{index:06d}.depth.png")
        save(frames[index], replica / f"frame{index:06d}.png")  # Replica: "depth" sorts before "frame"
        depth(index).save(replica / f"depth{index:06d}.png")
        save(frames[index], tum_like / f"{index:06d}.png")  # colour's names are a prefix of depth's
        depth(index).save(tum_like / f"{index:06d}_depth.png")
    with pytest.raises(VideoReadError, match=r"several kinds: frame-\*\.color\.png \(3, RGB\), "
                                             r"frame-\*\.depth\.png \(3, I;16\)") as caught:
        open_video(seven_scenes)
    with pytest.raises(VideoReadError, match="several kinds"):
        open_video(seven_scenes / "*.png")  # a pattern of both kinds is no way around it
    for folder, suggested in ((seven_scenes, "frame-*.color.png"), (replica, "frame*.png"),
                              (tum_like, "[0-9][0-9][0-9][0-9][0-9][0-9].png")):
        with pytest.raises(VideoReadError) as caught:
            open_video(folder)
        assert str(caught.value).endswith(f"such as {str(folder / suggested)!r}")
        with open_video(folder / suggested) as source:  # the pattern it names picks the colour frames
            assert source.info.num_frames == 3 and torch.equal(source.read([0, 1, 2]), frames[:3])
    with open_video(seven_scenes / "frame-*.color.png") as source:
        assert source.info.name == f"{tmp_path.name}/seq-01/frame-*.color.png"  # its last two folders, the pattern


@pytest.mark.parametrize("unit, first, step", [
    (1e-9, 1403636579763555584, 50_000_000),  # EuRoC: nanoseconds, at 20 a second
    (1e-3, 1700000000123, 33),  # a phone app: Unix milliseconds, at about 30 a second
])
def test_whole_number_timestamps_are_told_from_frame_numbers(frames, tmp_path, unit, first, step):
    for index in range(4):
        save(frames[index], tmp_path / f"{first + index * step}.png")
    with open_video(tmp_path) as source:
        assert source.info.fps == pytest.approx(1 / (step * unit))
        assert source.frame_times([3]).tolist() == pytest.approx([3 * step * unit])
        assert source.frame_numbers([0, 3]).tolist() == [0, 3]  # not frame numbers


def test_whole_numbers_of_no_rate_are_shown_one_after_another(frames, tmp_path):
    for index in range(3):  # too many digits for a long; no unit gives a frame rate
        save(frames[index], tmp_path / f"{10**19 * (index + 1)}.png")
    with pytest.warns(UserWarning, match="shown one after another"):
        source = open_video(tmp_path)
    with source:
        assert source.info.fps == 30.0 and torch.equal(source.read([0, 1, 2]), frames[:3])


def test_names_that_are_not_seconds_and_a_stray_image(frames, tmp_path):
    renders, arkit, multi = (tmp_path / name for name in ("renders", "arkit", "scans"))
    renders.mkdir()
    arkit.mkdir()
    for index in range(4):  # a version and a frame number, not seconds
        save(frames[index], renders / f"render_v2.{1001 + index}.png")
    with open_video(renders) as source:
        assert source.info.fps == 30.0 and source.frame_numbers([0, 3]).tolist() == [1001, 1004]
    stems = ["41069021_3051.384", "41069021_3051.5", "41069021_3052", "41069021_3052.25"]  # seconds written as %g
    for place in (3, 0, 2, 1):
        save(frames[place], arkit / f"{stems[place]}.png")
    save(frames[5], arkit / "preview.png")
    with pytest.warns(UserWarning, match="1 image.*left out: preview.png"):
        source = open_video(arkit)
    with source:
        assert source.info.num_frames == 4 and torch.equal(source.read([0, 1, 2, 3]), frames[:4])
        assert source.frame_times([2]).tolist() == pytest.approx([3052 - 3051.384])
        assert source.clock_start == pytest.approx(3051.384)
    for scene, part in (("scene0000_00", frames[:3]), ("scene0001_00", frames[3:6])):
        (multi / scene / "color").mkdir(parents=True)
        for index, frame in enumerate(part):
            save(frame, multi / scene / "color" / f"{index}.png")
    with open_video(multi / "*" / "color" / "*.png") as source:  # one folder after another
        assert torch.equal(source.read(list(range(6))), frames[:6])


def test_folders_and_patterns_without_usable_images(frames, tmp_path, monkeypatch):
    floats = tmp_path / "floats"
    floats.mkdir()
    Image.fromarray(np.zeros((4, 5), dtype=np.float32)).save(floats / "0.tif")
    with pytest.raises(VideoReadError, match="0.tif: holds floating-point samples"):
        open_video(floats)
    scene = tmp_path / "scene0000_00"
    for part in ("color", "depth", "pose"):
        (scene / part).mkdir(parents=True)
    with pytest.raises(VideoReadError, match="without images.*its folders: color, depth, pose"):
        open_video(scene)
    with pytest.raises(VideoReadError, match="matches no image"):
        open_video(scene / "color" / "*.jpg")
    mixed = scene / "color"
    save(frames[0], mixed / "0.jpg")
    save(frames[1, :, :30, :40], mixed / "1.jpg")
    (mixed / "2.jpg").write_bytes(b"not a jpeg")
    with open_video(mixed) as source:
        assert source.info.name == "scene0000_00/color" and source.info.num_frames == 3
        with pytest.raises(VideoReadError, match=r"1\.jpg: is 40x30, the first image 0\.jpg 80x60"):
            source.read([1])
        with pytest.raises(VideoReadError, match=r"2\.jpg: cannot be read as an image"):
            list(source.iter_sampled(2))
    for name, value in (("YOLO_OFFLINE", "True"), ("YOLO_AUTOINSTALL", "False"), ("YOLO_CONFIG_DIR", str(tmp_path))):
        monkeypatch.setenv(name, value)  # read when Ultralytics is first imported: it must not install pi-heif
    import ultralytics.utils.patches  # noqa: F401 - replaces PIL's Image.open, as a user's YOLO import does

    with open_video(mixed) as source, pytest.raises(VideoReadError, match=r"2\.jpg: cannot be read as an image"):
        source.read([2])


def test_the_working_folder_and_names_that_are_not_utf8(frames, tmp_path, monkeypatch):
    from seetrek_torch.pipeline.cache import content_hash

    for index in range(3):
        save(frames[index], os.path.join(os.fsencode(tmp_path), b"caf\xe9_%d.png" % index))  # Latin-1 names
    monkeypatch.chdir(tmp_path)
    with open_video(".") as source:
        assert source.info.num_frames == 3 and source.info.name == os.path.join(*tmp_path.parts[-2:])
    assert len(content_hash(".")) == 64


def test_a_stalled_image_read_keeps_no_process_from_exiting(frames, tmp_path):
    for index in range(6):
        save(frames[index], tmp_path / f"{index}.png")
    script = f"""
import time
from seetrek_torch.errors import VideoReadError
from seetrek_torch.video import frame_folder, open_video
decoded = frame_folder._decoded_image
def stalled(path):  # a read that hangs, as on a mount whose server went away
    if path.endswith("4.png"):
        time.sleep(120)
    return decoded(path)
frame_folder._decoded_image = stalled
try:
    list(open_video({str(tmp_path)!r}).iter_sampled(1))
except VideoReadError as error:
    print("raised:", error)
"""
    began = time.monotonic()
    run = subprocess.run([sys.executable, "-c", script], env={**os.environ, "SEETREK_DECODE_TIMEOUT": "2"},
                         capture_output=True, text=True, timeout=100)
    assert "raised:" in run.stdout and "made no progress for 2 s" in run.stdout, run.stderr[-2000:]
    assert time.monotonic() - began < 60  # not held until the 120 s read ends


def test_a_scan_stopped_early_stops_its_decoding_threads(frames, tmp_path):
    for index in range(NUM_FRAMES):
        save(frames[index], tmp_path / f"{index}.png")
    with open_video(tmp_path, decoder_threads=2) as source:
        chunks = source.iter_sampled(1, chunk_size=2)
        next(chunks)
        chunks.close()
    deadline = time.monotonic() + 5.0  # the watched decoding thread notices within 0.1 s that its reader left
    while any(thread.name.startswith("seetrek-image") for thread in threading.enumerate()):
        assert time.monotonic() < deadline, "the scan's decoding threads outlived it"
        time.sleep(0.05)
