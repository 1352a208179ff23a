"""Shared fixtures: the built detector and short rendered videos written to real files."""

import os
from pathlib import Path

import pytest
import torch

from seetrek_torch.semantics.detector_build import build_detector

# Tests may talk to loopback only. Ray reads this variable once, when ray is first imported, and pytest imports
# this file before any test module (and whatever those import): set here, Ray takes 127.0.0.1 as this node's
# address whichever import of it comes first, and the subprocesses the tests start inherit it.
# seetrek_torch.distributed.start_local_ray, which the Ray tests start Ray with, sets it too, but only while Ray
# is not imported yet.
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "examples" / "data" / "room.mp4"


@pytest.fixture(scope="session")
def built_detector() -> Path:
    """The default ONNX detector (a no-op when `make` has already built it)."""
    return build_detector()


@pytest.fixture(scope="session")
def walk_video(tmp_path_factory) -> Path:
    """A 3-second hand-held walk through the rendered room, 320x240 at 30 fps, as an mp4 file."""
    from seetrek_torch.geometry.intrinsics import default_intrinsics
    from seetrek_torch.testing import render_room, smooth_path, write_video

    rotations, centers = smooth_path(900)
    size = (240, 320)
    frames = render_room(rotations[:90], centers[:90], default_intrinsics(*size).float(), size)
    path = tmp_path_factory.mktemp("videos") / "walk.mp4"
    write_video(frames, path, fps=30)
    return path


@pytest.fixture(scope="session")
def corrupt_video(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("videos") / "corrupt.mp4"
    path.write_bytes(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(0), dtype=torch.uint8).numpy().tobytes())
    return path


@pytest.fixture(scope="session")
def short_videos(tmp_path_factory) -> list[Path]:
    """Two 1.6-second walks through two parts of the rendered room, 160x120 at 30 fps, as mp4 files."""
    from seetrek_torch.geometry.intrinsics import default_intrinsics
    from seetrek_torch.testing import render_room, smooth_path, write_video

    rotations, centers = smooth_path(900)
    size = (120, 160)
    folder = tmp_path_factory.mktemp("short_videos")
    paths = []
    for start in (300, 600):
        frames = render_room(rotations[start:start + 48], centers[start:start + 48], default_intrinsics(*size).float(), size)
        paths.append(folder / f"walk_{start}.mp4")
        write_video(frames, paths[-1], fps=30)
    return paths


@pytest.fixture(scope="session")
def analysis_cache_dir(tmp_path_factory) -> Path:
    """One analysis cache for the whole session, so each test video is analysed once."""
    return tmp_path_factory.mktemp("analysis_cache")


@pytest.fixture(scope="session")
def room_frames() -> torch.Tensor:
    """A 2-second walk through the rendered room, 160x120 at 30 fps, as uint8 (60, 3, 120, 160) frames."""
    from seetrek_torch.geometry.intrinsics import default_intrinsics
    from seetrek_torch.testing import render_room, smooth_path

    rotations, centers = smooth_path(900)
    size = (120, 160)
    return render_room(rotations[300:360], centers[300:360], default_intrinsics(*size).float(), size, chunk_size=16)
