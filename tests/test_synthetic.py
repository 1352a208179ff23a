"""Tests of the synthetic room: rendering geometry, determinism, camera paths and file writers."""

import math

import pytest
import torch
import torch.nn.functional as F
from skimage import data as skimage_data

from seetrek_torch.errors import InputError
from seetrek_torch.testing import (
    POSTERS,
    ROOM_MAX,
    ROOM_MIN,
    look_at,
    pan_path,
    read_tum_trajectory,
    render_room,
    smooth_path,
    static_path,
    surface_color,
    write_tum_trajectory,
    write_video,
)

HEIGHT, WIDTH = 120, 160


def intrinsics(height: int = HEIGHT, width: int = WIDTH) -> torch.Tensor:
    focal = 0.5 * width / math.tan(math.radians(30.0))
    return torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def test_render_is_deterministic_and_independent_of_chunking_and_threads():
    """The same frames for any chunk size and any number of torch threads: a benchmark's cached render must
    not depend on how the process that made it was set up (a grey level in a few pixels sent an H.264
    encode, and the odometry on it, elsewhere). The renderer's products are elementwise in a fixed order."""
    rotations, centers = smooth_path(6)
    first = render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), chunk_size=1)
    assert first.dtype == torch.uint8 and first.shape == (6, 3, HEIGHT, WIDTH)
    assert torch.equal(first, render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), chunk_size=4))
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):  # in chunks of two, a batched matrix product rounded the second frame by thread count
            torch.set_num_threads(count)
            assert torch.equal(first, render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), chunk_size=2))
    finally:
        torch.set_num_threads(threads)
    assert first.float().std() > 20  # textured, not flat


@pytest.mark.parametrize("yaw, pitch, center", [(0.0, 0.0, (0.0, 0.0, 0.0)), (35.0, 25.0, (1.0, -0.4, 0.8)),
                                                (-120.0, -10.0, (-2.0, 0.5, 1.5))])
def test_pixels_show_the_texture_where_their_rays_meet_the_room(yaw, pitch, center):
    rotations, centers = static_path(1, center=center, yaw_degrees=yaw, pitch_degrees=pitch)
    image = render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH))[0].float()
    # Rays of a pixel grid, intersected with the box here independently of the renderer.
    rows, columns = torch.meshgrid(torch.arange(3, HEIGHT, 9), torch.arange(2, WIDTH, 11), indexing="ij")
    pixels = torch.stack([columns.flatten(), rows.flatten(), torch.ones(rows.numel(), dtype=torch.long)], 1).double()
    directions = pixels @ torch.linalg.inv(intrinsics().double()).T @ rotations[0].double().T
    origin = centers[0].double()
    exits = torch.stack([torch.where(directions[:, a] > 0, ROOM_MAX[a] - origin[a], ROOM_MIN[a] - origin[a])
                         / directions[:, a] for a in range(3)], 1)
    points = origin + exits.min(1).values[:, None] * directions
    expected = surface_color(points.float())
    rendered = image[:, rows.flatten(), columns.flatten()].T
    assert (rendered - expected).abs().max() <= 1.0


@pytest.mark.parametrize("image", ["astronaut", "coffee", "rocket", "camera"])
def test_projected_poster_shows_its_photo_upright(image):
    poster = next(p for p in POSTERS if p.image == image)
    corners = poster.corners()
    center = corners.mean(0)
    # right x down is the viewing direction (as for the camera's x, y, z), so its opposite points inward.
    inward = -F.normalize(torch.linalg.cross(corners[1] - corners[0], corners[3] - corners[0]), dim=0)
    camera = center + 2.0 * inward
    rotations = look_at(camera[None], center[None])
    rendered = render_room(rotations, camera[None], intrinsics(), (HEIGHT, WIDTH))[0].float()
    # The corners project to the rectangle the pinhole model predicts, centred on the principal point.
    projected = (corners - camera) @ rotations[0] @ intrinsics().T
    projected = projected[:, :2] / projected[:, 2:]
    focal = intrinsics()[0, 0]
    half = torch.tensor([poster.width, poster.height]) / 2 / 2.0 * focal
    signs = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    assert torch.allclose(projected, torch.tensor([WIDTH / 2, HEIGHT / 2]) + signs * half, atol=1e-3)
    # Inside that rectangle the render shows the photo itself, not mirrored or flipped.
    left, top = (projected[0] + 1.5).ceil().long().tolist()
    right, bottom = (projected[2] - 1.5).floor().long().tolist()
    crop = F.interpolate(rendered[None, :, top:bottom, left:right], size=(12, 12), mode="area")[0]
    photo = _photo_tensor(image)
    photo = F.interpolate(photo[None], size=(12, 12), mode="area")[0]
    error = (crop - photo).abs().mean()
    assert error < 12
    assert error < (crop - photo.flip(2)).abs().mean() and error < (crop - photo.flip(1)).abs().mean()
    # Just outside the top-left corner, 2 cm into the 4 cm frame (1.4 pixels at 2 m), it is dark.
    column, row = (projected[0] - 1.4).round().long().tolist()
    assert rendered[:, row, column].max() < 40


def _photo_tensor(name: str) -> torch.Tensor:
    photo = torch.from_numpy(getattr(skimage_data, name)()).float()
    return photo.expand(3, -1, -1) if photo.ndim == 2 else photo.permute(2, 0, 1)


@pytest.mark.parametrize("path", [smooth_path(90), pan_path(90), static_path(5)])
def test_paths_are_rotations_inside_the_room(path):
    rotations, centers = path
    identity = torch.eye(3).expand_as(rotations)
    assert torch.allclose(rotations.transpose(1, 2) @ rotations, identity, atol=1e-5)
    assert torch.allclose(torch.linalg.det(rotations), torch.ones(len(rotations)), atol=1e-5)
    assert (centers > torch.tensor(ROOM_MIN) + 0.5).all() and (centers < torch.tensor(ROOM_MAX) - 0.5).all()
    # The camera's y axis points roughly down (+y in the world): no upside-down views.
    assert (rotations[:, 1, 1] > 0.8).all()


def test_path_shapes_and_motion():
    rotations, centers = smooth_path(600)  # the sample video's path: 20 s at 30 fps
    steps = (centers[1:] - centers[:-1]).norm(dim=1)
    assert steps.max() < 0.03 and steps.min() > 0.01  # 0.3 to 0.9 m/s, no jumps
    relative = rotations[:-1].transpose(1, 2) @ rotations[1:]
    turn = torch.acos(((relative.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1))
    assert torch.rad2deg(turn).max() < 2
    pan_rotations, pan_centers = pan_path(10, sweep_degrees=90)
    assert torch.equal(pan_centers, pan_centers[:1].expand(10, 3))
    yaw = torch.rad2deg(torch.atan2(pan_rotations[:, 0, 2], pan_rotations[:, 2, 2]))
    assert torch.allclose(yaw[[0, -1]], torch.tensor([-90.0, 0.0]), atol=1e-3)
    static_rotations, _ = static_path(3)
    assert torch.allclose(static_rotations, torch.eye(3).expand(3, 3, 3), atol=1e-6)


def test_look_at_points_the_optical_axis_at_the_target():
    centers = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.5, -1.0]])
    targets = torch.tensor([[1.0, 0.2, 2.0], [-2.0, 0.0, 0.0]])
    rotations = look_at(centers, targets, roll=torch.tensor([0.0, 0.3]))
    forward = F.normalize(targets - centers, dim=1)
    assert torch.allclose(rotations[:, :, 2], forward, atol=1e-6)
    with pytest.raises(InputError, match="straight up or down"):
        look_at(centers[:1], torch.tensor([[0.0, 1.0, 0.0]]))


def test_render_rejects_bad_arguments():
    rotations, centers = static_path(1)
    with pytest.raises(InputError, match="inside"):
        render_room(rotations, torch.tensor([[5.0, 0.0, 0.0]]), intrinsics(), (HEIGHT, WIDTH))
    with pytest.raises(InputError, match="rotations"):
        render_room(rotations[0], centers, intrinsics(), (HEIGHT, WIDTH))
    with pytest.raises(InputError, match="intrinsics"):
        render_room(rotations, centers, intrinsics()[:2], (HEIGHT, WIDTH))


def test_tum_round_trip(tmp_path):
    rotations, centers = smooth_path(20)
    timestamps = torch.arange(20, dtype=torch.float64) / 30
    path = tmp_path / "trajectory.txt"
    write_tum_trajectory(path, timestamps, rotations, centers)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#") and len(lines) == 21 and len(lines[1].split()) == 8
    read_timestamps, read_rotations, read_centers = read_tum_trajectory(path)
    assert torch.allclose(read_timestamps, timestamps, atol=1e-6)
    assert torch.allclose(read_rotations, rotations, atol=1e-6)
    assert torch.allclose(read_centers, centers, atol=1e-6)


def test_write_video_checks_frames(tmp_path):
    frames = torch.zeros(2, 3, 11, 16, dtype=torch.uint8)
    with pytest.raises(InputError, match="even"):
        write_video(frames, tmp_path / "odd.mp4")
    with pytest.raises(InputError, match="uint8"):
        write_video(frames.float(), tmp_path / "float.mp4")
    with pytest.raises(InputError, match="no frames"):
        write_video(iter([]), tmp_path / "empty.mp4")
