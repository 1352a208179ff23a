"""Tests of the rendered room's objects: configurable posters, photo options, free-standing boards, the orbit
path, and the object scenes with their truth (seetrek_torch.testing.room, camera_paths, scenes)."""

import dataclasses
import importlib.util
import json
import math

import pytest
import torch
import torch.nn.functional as F

from seetrek_torch.errors import InputError
from seetrek_torch.testing import (
    FRAME_WIDTH,
    OBJECT_SCENES,
    POSTERS,
    ROOM_MAX,
    ROOM_MIN,
    Board,
    ObjectScene,
    Poster,
    SceneObject,
    look_at,
    orbit_path,
    photo,
    project_objects,
    render_room,
    room_diagonal,
    smooth_path,
    static_path,
)
from seetrek_torch.testing import room

HEIGHT, WIDTH = 120, 160
HAS_ULTRALYTICS = importlib.util.find_spec("ultralytics") is not None


def intrinsics(height: int = HEIGHT, width: int = WIDTH) -> torch.Tensor:
    focal = 0.5 * width / math.tan(math.radians(30.0))
    return torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def fingerprint(frames: torch.Tensor) -> torch.Tensor:
    """Per frame: the mean of each channel and four projections of the grey image on fixed +-1 patterns.

    A one-level change of 0.01% of the pixels (what batching or a CPU's vector width can do) moves a value by
    about 2e-4; moving one poster by 1 cm moves it by 0.14, mirroring one by 1.0.
    """
    _, _, height, width = frames.shape
    y, x = torch.meshgrid(torch.arange(height, dtype=torch.int64), torch.arange(width, dtype=torch.int64), indexing="ij")
    values = frames.double()
    rows = [values.mean((2, 3))]
    grey = values.mean(1)
    for k in range(1, 5):
        mixed = (x * 374761393 + y * 668265263 + k * 1442695041) & 0xFFFFFFFF
        mixed = ((mixed ^ (mixed >> 13)) * 1274126177) & 0xFFFFFFFF
        sign = ((mixed >> 16) & 1).double() * 2 - 1
        rows.append((grey * sign).mean((1, 2))[:, None])
    return torch.cat(rows, 1)


def _reference_views() -> tuple[torch.Tensor, torch.Tensor]:
    views = [static_path(1, yaw_degrees=y, pitch_degrees=p) for y, p in [(0, 5), (90, 5), (180, 5), (-90, 5),
                                                                         (30, -60), (-30, 60)]]
    walk_rotations, walk_centers = smooth_path(90)
    rotations = torch.cat([v[0] for v in views] + [walk_rotations[[10, 55]]])
    centers = torch.cat([v[1] for v in views] + [walk_centers[[10, 55]]])
    return rotations, centers


# The fingerprints of these views rendered by the renderer before posters became configurable (commit d06a3d3).
BEFORE = [[110.2514, 73.9737, 61.6673, 0.4895, 0.3556, -0.4809, 0.3316],
          [60.8171, 88.1059, 98.846, -0.0016, 0.0992, 0.0994, -0.089],
          [111.716, 88.3066, 67.7706, 0.0027, 0.2004, -0.2619, -0.6194],
          [69.0576, 91.0146, 59.2427, -0.156, 0.2901, -0.1221, -0.3878],
          [83.1208, 84.9316, 102.8266, 0.0202, 0.1961, -0.0359, -0.2932],
          [125.5467, 100.2564, 72.0139, -0.2772, 0.1491, -0.2092, -0.1478],
          [66.9657, 96.2636, 106.0281, 0.0888, 0.125, 0.318, -0.1351],
          [93.3924, 97.4359, 69.282, 0.1376, 0.4237, -0.1989, -0.8175]]


def test_default_render_is_the_one_before_posters_were_configurable():
    rotations, centers = _reference_views()
    frames = render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), chunk_size=1)
    assert torch.allclose(fingerprint(frames), torch.tensor(BEFORE, dtype=torch.float64), atol=5e-3, rtol=0)
    explicit = render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), chunk_size=1, posters=list(POSTERS),
                           boards=[])
    assert torch.equal(explicit, frames)


def test_poster_sets_change_the_walls_and_keep_their_own_textures():
    poster = next(p for p in POSTERS if p.image == "astronaut")
    rotations, camera = _facing(poster.corners(), 2.0)
    default = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH))
    bare = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH), posters=())
    moved = (dataclasses.replace(poster, image="chelsea"),)
    other = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH), posters=moved)
    middle = (slice(None), slice(None), slice(HEIGHT // 2 - 10, HEIGHT // 2 + 10), slice(WIDTH // 2 - 10, WIDTH // 2 + 10))
    assert (default[middle].float() - bare[middle].float()).abs().mean() > 20
    assert (other[middle].float() - default[middle].float()).abs().mean() > 20
    # each set's textures are its own: going back to the default set gives the default render again
    assert torch.equal(render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH)), default)
    assert torch.equal(render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH), posters=moved), other)


def test_photo_crop_mirror_and_sources():
    full = photo("chelsea")
    assert full.shape == (3, 300, 451) and full.dtype == torch.float32
    assert torch.equal(photo("chelsea", mirror=True), full.flip(2))
    crop = photo("chelsea", (0.1, 0.0, 0.9, 0.5))
    assert crop.shape == (3, 150, round(0.9 * 451) - round(0.1 * 451))
    assert torch.equal(crop, full[:, :150, round(0.1 * 451):round(0.9 * 451)])
    left, right = photo("stereo_motorcycle"), photo("stereo_motorcycle_right")
    assert left.shape == right.shape and not torch.equal(left, right)
    assert photo("camera").shape == (3, 512, 512)  # a grey photo comes as three equal channels
    # a poster's height follows the shown photo's aspect ratio
    assert Poster("chelsea", "front", 3, 1.5, 1.0, crop=(0.0, 0.0, 1.0, 0.5)).height == pytest.approx(150 / 451, rel=1e-6)
    with pytest.raises(InputError, match="unknown photo"):
        photo("no_such_photo")
    with pytest.raises(InputError, match="crop"):
        photo("chelsea", (0.5, 0.0, 0.4, 1.0))
    with pytest.raises(InputError, match="crop"):
        Poster("chelsea", "front", 3, 1.5, 1.0, crop=(0, 0, 1))
    with pytest.raises(InputError, match="face"):
        Poster("chelsea", "window", 3, 1.5, 1.0)
    with pytest.raises(InputError, match="width"):
        Board("chelsea", (0, 0, 0), 0.0, 0.0)
    with pytest.raises(InputError, match="frame"):
        Board("chelsea", (0, 0, 0), 0.0, 1.0, frame=-0.1)


@pytest.mark.skipif(not HAS_ULTRALYTICS, reason="Ultralytics' assets come with the ultralytics package")
def test_ultralytics_assets_are_photos():
    assert photo("bus.jpg").shape == (3, 1080, 810)
    assert photo("zidane.jpg").shape == (3, 720, 1280)
    with pytest.raises(InputError, match="no such file"):
        photo("missing.jpg")


def _facing(corners: torch.Tensor, distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """A camera ``distance`` in front of a photo's centre, looking at it square on."""
    center = corners.mean(0)
    inward = -F.normalize(torch.linalg.cross(corners[1] - corners[0], corners[3] - corners[0]), dim=0)
    camera = center + distance * inward
    return look_at(camera[None], center[None]), camera[None]


def _projected(corners: torch.Tensor, rotations: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
    projected = (corners - camera) @ rotations[0] @ intrinsics().T
    return projected[:, :2] / projected[:, 2:]


def _crop_error(rendered: torch.Tensor, projected: torch.Tensor, shown: torch.Tensor) -> tuple[float, float]:
    """Mean difference between the rendered photo rectangle and the photo, and the same for the photo mirrored."""
    left, top = (projected[0] + 1.5).ceil().long().tolist()
    right, bottom = (projected[2] - 1.5).floor().long().tolist()
    crop = F.interpolate(rendered[None, :, top:bottom, left:right].float(), size=(12, 12), mode="area")[0]
    small = F.interpolate(shown[None], size=(12, 12), mode="area")[0]
    return float((crop - small).abs().mean()), float((crop - small.flip(2)).abs().mean())


@pytest.mark.parametrize("yaw", [0.0, 40.0, -125.0])
def test_board_shows_its_photo_upright_where_the_pinhole_model_puts_it(yaw):
    board = Board("coffee", (0.3, 0.2, -0.4), yaw, 0.9, crop=(0.2, 0.0, 0.8, 0.9), frame=FRAME_WIDTH)
    corners = board.corners()
    assert torch.allclose(corners.mean(0), torch.tensor(board.center))
    rotations, camera = _facing(corners, 1.8)
    # a camera facing the board's front looks along the yaw of the paths' convention
    forward = rotations[0][:, 2]
    assert math.degrees(math.atan2(float(forward[0]), float(forward[2]))) == pytest.approx(yaw, abs=1e-3)
    rendered = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH), boards=[board])[0]
    projected = _projected(corners, rotations, camera)
    half = torch.tensor([board.width, board.height]) / 2 / 1.8 * intrinsics()[0, 0]
    signs = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    assert torch.allclose(projected, torch.tensor([WIDTH / 2, HEIGHT / 2]) + signs * half, atol=1e-3)
    error, mirrored = _crop_error(rendered, projected, photo("coffee", board.crop))
    assert error < 12 and error < mirrored
    # its dark frame lies just outside the photo, 2 cm into the 4 cm
    column, row = (projected[0] - 0.02 / 1.8 * intrinsics()[0, 0]).round().long().tolist()
    assert rendered[:, row, column].max() < 40


def test_boards_hide_what_lies_behind_them_and_show_their_back_from_behind():
    poster = next(p for p in POSTERS if p.image == "chelsea")
    rotations, camera = _facing(poster.corners(), 2.5)
    wall = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH))[0]
    inward = (camera[0] - poster.corners().mean(0)) / 2.5
    yaw = math.degrees(math.atan2(-float(inward[0]), -float(inward[2])))
    middle = tuple((camera[0] + poster.corners().mean(0)) / 2)
    near = Board("astronaut", middle, yaw, 0.6, frame=0.0)
    far = Board("coffee", tuple(torch.tensor(middle) - 0.3 * inward), yaw, 0.6, frame=0.0)
    seen = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH), boards=[far, near])[0]
    also = render_room(rotations, camera, intrinsics(), (HEIGHT, WIDTH), boards=[near, far])[0]
    assert torch.equal(seen, also)  # the nearer board wins whatever the order
    projected = _projected(near.corners(), rotations, camera)
    error, mirrored = _crop_error(seen, projected, photo("astronaut"))
    assert error < 20 and error < mirrored / 3  # 66 pixels of a 512-pixel photo: some aliasing
    assert (seen.float() - wall.float()).abs().mean() > 10
    # from behind: the back, not the photo mirrored
    behind_rotations, behind = _facing(near.corners(), -1.0)
    back = render_room(behind_rotations, behind, intrinsics(), (HEIGHT, WIDTH), boards=[near])[0]
    center = back[:, HEIGHT // 2 - 15:HEIGHT // 2 + 15, WIDTH // 2 - 15:WIDTH // 2 + 15].float()
    shown = F.interpolate(photo("astronaut")[None], size=(30, 30), mode="area")[0]
    assert (center - shown.flip(2)).abs().mean() > 30 and center.std() > 5


def test_boards_must_stand_inside_the_room():
    rotations, centers = static_path(1)
    with pytest.raises(InputError, match="inside the room"):
        render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), boards=[Board("chelsea", (2.9, 0, 0), 0, 1.0)])
    with pytest.raises(InputError, match="Board"):
        render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), boards=[POSTERS[0]])
    with pytest.raises(InputError, match="Poster"):
        render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), posters=["astronaut"])


def test_smooth_path_gaze_turns_the_view_off_the_walk():
    rotations, centers = smooth_path(60)
    same, _ = smooth_path(60, gaze_degrees=0.0)
    assert torch.equal(rotations, same)
    turned, turned_centers = smooth_path(60, gaze_degrees=90.0, sway_degrees=0.0)
    assert torch.equal(turned_centers, centers)
    # looking straight out of the ellipse: the view points away from the middle of the room
    forward = turned[:, :, 2]
    outward = F.normalize(centers * torch.tensor([1.0, 0.0, 1.0]), dim=1)
    assert ((forward * outward).sum(1) > 0.9).all()


@pytest.mark.parametrize("focus", [(0.0, 0.0), (0.6, 0.0), (1.5, 1.5)])
def test_orbit_path_looks_at_its_focus(focus):
    rotations, centers = orbit_path(120, radii=(2.2, 1.9), focus=focus, sway_degrees=0.0, pitch_degrees=0.0)
    identity = torch.eye(3).expand_as(rotations)
    assert torch.allclose(rotations.transpose(1, 2) @ rotations, identity, atol=1e-5)
    assert (centers > torch.tensor(ROOM_MIN) + 0.5).all() and (centers < torch.tensor(ROOM_MAX) - 0.5).all()
    targets = centers * torch.tensor([focus[0], 0.0, focus[1]])
    wanted = F.normalize((targets - centers) * torch.tensor([1.0, 0.0, 1.0]), dim=1)
    level = F.normalize(rotations[:, :, 2] * torch.tensor([1.0, 0.0, 1.0]), dim=1)
    assert ((level * wanted).sum(1) > 0.999).all()
    assert (rotations[:, 1, 1] > 0.9).all()  # upright
    with pytest.raises(InputError, match="own position"):
        orbit_path(10, focus=(1.0, 1.0))


def test_scene_truth_lies_on_the_photos_inside_the_room():
    for name, scene in OBJECT_SCENES.items():
        assert scene.name == name and len(scene.objects) >= 6
        centers = scene.centers()
        assert centers.shape == (len(scene.objects), 3)
        assert (centers >= torch.tensor(ROOM_MIN)).all() and (centers <= torch.tensor(ROOM_MAX)).all()
        for obj, center in zip(scene.objects, centers):
            assert torch.allclose(center, obj.item.corners().mean(0))
        counts = scene.counts()
        assert sum(counts.values()) == len(scene.objects) and max(counts.values()) >= 2  # several of a class
        # two objects of a class stand at least a metre apart
        for label in counts:
            same = centers[[i for i, o in enumerate(scene.objects) if o.label == label]]
            if len(same) > 1:
                distances = torch.cdist(same, same) + 100 * torch.eye(len(same))
                assert float(distances.min()) >= 1.0
        json.dumps(scene.definition())  # the render cache keys on it
    assert room_diagonal() == pytest.approx(math.sqrt(36 + 9 + 25))


def test_scene_paths_stay_clear_of_boards_and_show_every_object():
    for scene in OBJECT_SCENES.values():
        rotations, centers = scene.camera_path()
        assert rotations.shape == (scene.num_frames, 3, 3) and centers.shape == (scene.num_frames, 3)
        assert (centers > torch.tensor(ROOM_MIN) + 0.5).all() and (centers < torch.tensor(ROOM_MAX) - 0.5).all()
        for board in scene.boards:  # never through a board, never closer than 0.5 m to its plane within it
            local = (centers - torch.tensor(board.center)) @ board.axes().T
            inside = (local[:, 0].abs() <= board.width / 2 + 0.3) & (local[:, 1].abs() <= board.height / 2 + 0.3)
            assert (local[inside, 2].abs() >= 0.5).all()
            assert not bool((local[1:, 2].sign() != local[:-1, 2].sign())[inside[1:] & inside[:-1]].any())
        picked = torch.arange(0, scene.num_frames, 4)  # the pipeline's sampled frames
        _, visible, obliquity = project_objects(scene, rotations[picked], centers[picked], intrinsics(480, 640), (480, 640))
        square = ((visible >= 0.999) & (obliquity <= 45.0)).sum(0)
        assert (square >= 4).all(), f"{scene.name}: objects seen whole and square in {square.tolist()} sampled frames"
        # some are seen in many frames
        assert int(((visible >= 0.3) & (obliquity <= 60.0)).sum(0).max()) >= 30


def test_project_objects_measures_view_share_obliquity_and_occlusion():
    poster = Poster("chelsea", "front", 3.0, 1.5, 1.0, frame=0.0)
    board = Board("astronaut", (0.0, 0.0, 1.5), 0.0, 0.5, frame=0.0)
    scene = ObjectScene("probe", (SceneObject("cat", poster), SceneObject("person", board)),
                        path={"kind": "smooth"})
    centers = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 2.0]])
    rotations = look_at(centers, torch.tensor([[0.0, 0.0, 2.5], [2.5, 0.0, 2.5], [1.0, 0.0, 3.0]]))
    boxes, visible, obliquity = project_objects(scene, rotations, centers, intrinsics(), (HEIGHT, WIDTH))
    # view 0, square on 3.5 m away: the board 1 m in front hides the poster's middle, and is seen whole
    assert 0.1 < float(visible[0, 0]) < 0.9 and float(visible[0, 1]) == 1.0
    assert float(obliquity[0, 0]) == pytest.approx(0.0, abs=1e-3)
    x0, y0, x1, y1 = boxes[0, 1].tolist()
    expected = 0.25 / 2.5 * float(intrinsics()[0, 0])
    assert (x0, x1) == (pytest.approx(WIDTH / 2 - expected, abs=0.05), pytest.approx(WIDTH / 2 + expected, abs=0.05))
    # view 1 turned 45 degrees away: part of each at most; view 2 behind the board: its back, not its photo
    assert float(visible[1, 0]) < 1.0
    assert float(visible[2, 1]) == 0.0 and float(obliquity[2, 1]) > 90.0
    with pytest.raises(InputError):
        project_objects(scene, rotations[0], centers, intrinsics(), (HEIGHT, WIDTH))


def test_scene_renders_its_objects(built_detector):
    """Each scene's photos, seen square on from 2 m at 640x480, are found by the detector as their class."""
    from seetrek_torch.semantics.detector import Detector

    detector = Detector("yolo26n")
    size = (480, 640)
    for scene in OBJECT_SCENES.values():
        views = [_facing(o.item.corners(), 2.0) for o in scene.objects]
        rotations, centers = torch.cat([v[0] for v in views]), torch.cat([v[1] for v in views])
        frames = scene.render(rotations, centers, intrinsics(*size), size, chunk_size=4)
        for obj, found in zip(scene.objects, detector.class_names(frames)):
            assert obj.label in found, f"{scene.name}: {obj.item.image} gave {found}"


def test_atlas_cache_is_per_poster_set():
    room._atlas.cache_clear()
    rotations, centers = static_path(1)
    render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH))
    render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), posters=POSTERS[:2])
    render_room(rotations, centers, intrinsics(), (HEIGHT, WIDTH), posters=list(POSTERS))
    info = room._atlas.cache_info()
    assert info.misses == 2 and info.hits >= 1
