"""Tests of image sequences as videos: folders of frames and glob patterns (ScanNet, TUM, 7-Scenes layouts)."""

import math
import threading
import time

import numpy as np
import pytest
import torch
from PIL import Image

from seetrek_torch.errors import InputError, VideoReadError
from seetrek_torch.testing import render_room, smooth_path
from seetrek_torch.video import open_video
from seetrek_torch.video.grey import grey_frames

NUM_FRAMES, HEIGHT, WIDTH = 12, 60, 80


@pytest.fixture(scope="module")
def frames() -> torch.Tensor:
    """12 distinct views of the rendered room, uint8 (12, 3, 60, 80)."""
    focal = 0.5 * WIDTH / math.tan(math.radians(30.0))
    intrinsics = torch.tensor([[focal, 0.0, WIDTH / 2], [0.0, focal, HEIGHT / 2], [0.0, 0.0, 1.0]])
    rotations, centers = smooth_path(NUM_FRAMES)
    return render_room(rotations, centers, intrinsics, (HEIGHT, WIDTH))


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


def test_a_folder_of_several_kinds_is_narrowed_by_a_pattern(frames, tmp_path):
    for index in range(3):  # 7-Scenes: colour and depth of each frame side by side
        save(frames[index], tmp_path / f"frame-{index:06d}.color.png")
        Image.fromarray(np.full((HEIGHT, WIDTH), index, dtype=np.uint16)).save(tmp_path / f"frame-{index:06d}.depth.png")
    with pytest.raises(VideoReadError, match=r"several kinds: frame-\*\.color\.png \(3\), frame-\*\.depth\.png \(3\)"):
        open_video(tmp_path)
    with open_video(tmp_path / "frame-*.color.png") as source:
        assert source.info.num_frames == 3 and source.info.name.endswith("frame-*.color.png")
        assert torch.equal(source.read([0, 1, 2]), frames[:3])


def test_folders_and_patterns_without_usable_images(frames, tmp_path):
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
