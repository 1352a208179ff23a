"""Beyond the paper: boxes kept, objects placed in 3D and merged, known poses, objects on the plots and in the prompt."""

import json
import warnings

import pytest
import torch

from conftest import SAMPLE
from seetrek_torch import InputError, SeeTrek, VideoAnalysis
from seetrek_torch.cli import main
from seetrek_torch.encoding.presets import load_preset
from seetrek_torch.encoding.prompt import build_prompt
from seetrek_torch.geometry.known_poses import sampled_poses
from seetrek_torch.objects.instances import merge_detections
from seetrek_torch.objects.lifting import lift_boxes
from seetrek_torch.objects.scene import find_objects
from seetrek_torch.pipeline.cache import AnalysisCache
from seetrek_torch.semantics.boxes import Boxes
from seetrek_torch.testing import smooth_path, write_tum_trajectory

K = torch.tensor([[200.0, 0.0, 160.0], [0.0, 200.0, 120.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


@pytest.fixture(scope="module")
def sample_objects(built_detector):
    """The sample video's analysis with objects, at every 8th frame to keep the suite quick."""
    seetrek = SeeTrek(objects=True, interval=8)
    return seetrek, seetrek.analyze(SAMPLE)


def _board(depth: float, half: float, count: int = 9) -> torch.Tensor:
    """A grid of (count^2, 3) points on a square board facing the camera at ``depth``."""
    side = torch.linspace(-half, half, count, dtype=torch.float64)
    x, y = torch.meshgrid(side, side, indexing="xy")
    return torch.stack([x.flatten(), y.flatten(), torch.full((count * count,), depth, dtype=torch.float64)], 1)


def _box_of(points: torch.Tensor) -> list[float]:
    pixels = (points / points[:, 2:]) @ K.T
    return [*pixels[:, :2].min(0).values.tolist(), *pixels[:, :2].max(0).values.tolist()]


def test_a_box_is_placed_at_its_object_not_the_wall_behind_it():
    board = _board(2.0, 0.3) + torch.tensor([0.2, -0.1, 0.0], dtype=torch.float64)
    wall = _board(4.0, 1.5, count=25)  # seen around and through the board's box
    boxes = Boxes(torch.tensor([0]), torch.tensor([_box_of(board)], dtype=torch.float32), torch.tensor([0.9]), ["cat"])
    positions, lifted = lift_boxes(boxes, torch.eye(3)[None], torch.zeros(1, 3), torch.tensor([True]),
                                   [(0, torch.cat([board, wall]).float())], K)
    assert lifted.tolist() == [True]
    assert torch.allclose(positions[0], torch.tensor([0.2, -0.1, 2.0]), atol=0.03)


def test_a_box_with_no_points_in_its_middle_takes_the_depth_of_its_edges():
    # a smooth cup: corners only along its outline, none in the middle half of its box
    outline = _board(2.0, 0.3)
    outline = outline[(outline[:, :2].abs() > 0.2).any(dim=1)]
    boxes = Boxes(torch.tensor([0]), torch.tensor([_box_of(outline)], dtype=torch.float32), torch.tensor([0.9]), ["cup"])
    positions, lifted = lift_boxes(boxes, torch.eye(3)[None], torch.zeros(1, 3), torch.tensor([True]),
                                   [(0, outline.float())], K)
    assert lifted.tolist() == [True] and torch.allclose(positions[0], torch.tensor([0.0, 0.0, 2.0]), atol=0.03)


def test_a_box_without_points_or_pose_is_left_out_and_never_nan():
    board = _board(2.0, 0.3)
    boxes = Boxes(torch.tensor([0, 0, 1]), torch.tensor([_box_of(board), [0, 0, 5, 5], _box_of(board)]),
                  torch.tensor([0.9, 0.9, 0.9]), ["cat", "cup", "cat"])
    positions, lifted = lift_boxes(boxes, torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3), torch.tensor([True, False]),
                                   [(0, board.float())], K)
    assert lifted.tolist() == [True, False, False] and torch.isfinite(positions).all()
    with pytest.warns(UserWarning, match="none of its 1 boxes"):
        assert find_objects(Boxes(torch.tensor([0]), torch.tensor([[0.0, 0, 5, 5]]), torch.tensor([0.5]), ["cup"]),
                            torch.eye(3)[None], torch.zeros(1, 3), torch.tensor([True]), [(0, board.float())], K,
                            torch.tensor([0]), (240, 320), "clip") == []


def test_detections_merge_by_class_and_place():
    # two cats 1 m apart at 2 m seen in frames 0-3, one in frame 4 only (a stray), a cup at the first cat
    labels = ["cat", "cat"] * 4 + ["cat", "cup", "cup"]
    frames = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, 4, 0, 1])
    noise = torch.tensor([[0.02, -0.01, 0.03], [-0.02, 0.01, 0.0]] * 4 + [[0.0, 0.0, 0.0]] * 3)
    places = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]] * 4 + [[3.0, 0.0, 2.0], [0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
    found = merge_detections(labels, places + noise, frames, torch.full((11,), 0.8), torch.full((11,), 2.0),
                             torch.arange(5) * 4)
    assert [(o.label, o.frames.tolist()) for o in found] == [("cat", [0, 4, 8, 12]), ("cat", [0, 4, 8, 12]),
                                                             ("cup", [0, 4])]
    assert {tuple(o.position.round().tolist()) for o in found if o.label == "cat"} == {(0.0, 0.0, 2.0), (1.0, 0.0, 2.0)}


def test_a_second_box_in_one_frame_does_not_split_an_object_but_two_side_by_side_stay_two():
    # frames 0-5: one cat, placed 0.15 m further right from frame 3 on; frame 2 has a second box 0.2 m right
    # of it (a part the detector boxed twice), which the later detections are nearer to
    labels = ["cat"] * 7
    places = torch.tensor([[0.0, 0.0, 2.0]] * 3 + [[0.15, 0.0, 2.0]] * 3 + [[0.2, 0.0, 2.0]])
    frames = torch.tensor([0, 1, 2, 3, 4, 5, 2])
    found = merge_detections(labels, places, frames, torch.full((7,), 0.8), torch.full((7,), 2.0), torch.arange(6) * 4)
    assert [o.frames.tolist() for o in found] == [[0, 4, 8, 12, 16, 20]]
    # two cats 0.2 m apart, within the merge radius, side by side in frames 0-3: two objects
    found = merge_detections(["cat"] * 8, torch.tensor([[0.0, 0.0, 2.0], [0.2, 0.0, 2.0]] * 4),
                             torch.tensor([0, 0, 1, 1, 2, 2, 3, 3]), torch.full((8,), 0.8), torch.full((8,), 2.0),
                             torch.arange(4) * 4)
    assert len(found) == 2


def test_a_part_box_of_an_object_is_not_another_object():
    board = _board(2.0, 0.3)
    whole = _box_of(board)
    part = [whole[0], (whole[1] + whole[3]) / 2, whole[2], whole[3]]  # its lower half, as at an image edge
    boxes = Boxes(torch.tensor([0, 0, 1]), torch.tensor([whole, part, whole]), torch.tensor([0.9, 0.5, 0.9]),
                  ["cat", "cat", "cat"])
    found = find_objects(boxes, torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3), torch.tensor([True, True]),
                         [(0, board.float())], K, torch.tensor([0, 4]), (240, 320), "clip")
    assert [(o.label, len(o.frames)) for o in found] == [("cat", 2)]


@pytest.mark.parametrize("second", ["inside the better box", "around the better box", "a sliver on the edge"])
def test_a_second_box_of_one_object_in_a_frame_is_not_another_object(second):
    board = _board(2.0, 0.3)
    x1, y1, x2, y2 = _box_of(board)
    other = {"inside the better box": [x1, y1, x2, (y1 + y2) / 2], "around the better box": [x1 - 20, y1 - 20, x2 + 30, y2],
             "a sliver on the edge": [x2 - 4, 0.0, 320.0, y2]}[second]
    boxes = Boxes(torch.tensor([0, 0, 1, 1]), torch.tensor([[x1, y1, x2, y2], other] * 2),
                  torch.tensor([0.9, 0.5] * 2), ["cat"] * 4)
    cloud = torch.cat([board, _board(2.0, 1.5, count=31)]).float()  # the board and what stands beside it
    found = find_objects(boxes, torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3), torch.tensor([True, True]),
                         [(0, cloud)], K, torch.tensor([0, 4]), (240, 320), "clip")
    assert [(o.label, len(o.frames)) for o in found] == [("cat", 2)]


def test_the_analysis_keeps_every_box_losslessly(sample_objects, tmp_path):
    _, analysis = sample_objects
    boxes = analysis.boxes
    assert len(boxes) > 20 and boxes.xyxy.dtype == torch.float32
    height, width = analysis.size
    assert (boxes.xyxy[:, :2] >= 0).all() and (boxes.xyxy[:, 2] <= width).all() and (boxes.xyxy[:, 3] <= height).all()
    for m, classes in enumerate(analysis.class_sets):
        on_frame = [label for label, frame in zip(boxes.label, boxes.frame.tolist()) if frame == m]
        assert set(on_frame) == set(classes) and len(on_frame) == int(analysis.detection_counts[m])
    again = VideoAnalysis.from_dict(json.loads(json.dumps(analysis.to_dict())))
    assert torch.equal(again.boxes.xyxy, boxes.xyxy) and torch.equal(again.boxes.score, boxes.score)
    assert torch.equal(again.boxes.frame, boxes.frame) and again.boxes.label == boxes.label
    assert [o.to_dict() for o in again.objects] == [o.to_dict() for o in analysis.objects]
    cache = AnalysisCache(tmp_path)
    seetrek, _ = sample_objects
    cache.store(SAMPLE, seetrek.config, analysis)
    cached = cache.load(SAMPLE, seetrek.config)
    assert cached.to_dict() == analysis.to_dict()


def test_objects_reach_the_plots_and_the_prompt(sample_objects):
    seetrek, analysis = sample_objects
    objects = analysis.objects
    assert objects and all(torch.isfinite(o.position).all() for o in objects)
    assert sum(analysis.object_counts().values()) == len(objects) and all(len(o.frames) >= 2 for o in objects)
    result = seetrek.encode(SAMPLE, analysis, "How many cats are there?")
    first = objects[0]
    assert f"\n{first.label} 1: (" in result.prompt and result.prompt.endswith("\nHow many cats are there?")
    plain = SeeTrek(interval=8).encode(SAMPLE, VideoAnalysis.from_dict({**analysis.to_dict(), "objects": None}))
    assert "Objects seen" not in plain.prompt and not torch.equal(plain.bev, result.bev)
    assert not torch.equal(plain.trajectory_3d, result.trajectory_3d)


def test_objects_are_off_by_default(built_detector, walk_video):
    analysis = SeeTrek(interval=8).analyze(walk_video)
    assert analysis.objects is None and analysis.units == "relative" and analysis.object_counts() == {}


@pytest.fixture(scope="module")
def walk_poses(walk_video, tmp_path_factory):
    """The true camera-to-world poses of ``walk_video``'s 90 frames: a TUM file, a tensor and a ScanNet folder."""
    rotations, centers = smooth_path(900)
    rotations, centers = rotations[:90].double(), centers[:90].double()
    folder = tmp_path_factory.mktemp("poses")
    write_tum_trajectory(folder / "walk.txt", torch.arange(90, dtype=torch.float64) / 30, rotations, centers)
    matrices = torch.eye(4, dtype=torch.float64).repeat(90, 1, 1)
    matrices[:, :3, :3], matrices[:, :3, 3] = rotations, centers
    scannet = folder / "pose"
    scannet.mkdir()
    for frame, matrix in enumerate(matrices):
        (scannet / f"{frame}.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for row in matrix.tolist()))
    return folder / "walk.txt", matrices, scannet


def test_known_poses_replace_the_odometry_in_metres(built_detector, walk_video, walk_poses):
    tum, matrices, scannet = walk_poses
    seetrek = SeeTrek(interval=8)
    analysis = seetrek.analyze(walk_video, poses=tum)
    truth = torch.linalg.inv(matrices[0]) @ matrices[analysis.frame_indices]
    assert analysis.units == "metres" and torch.allclose(analysis.positions.double(), truth[:, :3, 3], atol=1e-4)
    assert torch.allclose(analysis.rotations.double(), truth[:, :3, :3], atol=1e-4)
    for other in (matrices.float(), scannet):
        assert torch.allclose(seetrek.analyze(walk_video, poses=other).positions, analysis.positions, atol=1e-4)
    result = seetrek.encode(walk_video, analysis, "How far did I walk?")
    assert load_preset("default")["prompt"]["points"] not in result.prompt and "in metres" in result.prompt
    assert torch.allclose(result.points, analysis.positions[torch.searchsorted(analysis.frame_indices,
                                                                               result.keyframe_indices)])


def test_frames_exported_as_images_find_their_poses(built_detector, walk_video, walk_poses, tmp_path):
    """ScanNet exported every 3rd frame (color/3.png goes with pose/3.txt); TUM RGB-D's rgb/ named by the second
    each frame was taken, on the clock of its groundtruth.txt; ARKitScenes' lowres_wide/ and lowres_wide.traj
    (world-to-camera, the rotation as an axis times its angle)."""
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle
    from PIL import Image

    from seetrek_torch.video import open_video

    _, matrices, _ = walk_poses
    rotations, centers = matrices[:, :3, :3], matrices[:, :3, 3]
    with open_video(walk_video) as source:
        frames = source.read(list(range(90)))
    kept = list(range(0, 90, 3))
    color, pose, rgb, wide = (tmp_path / name for name in ("color", "pose", "rgb", "lowres_wide"))
    for folder in (color, pose, rgb, wide):
        folder.mkdir()
    clock = 1305031102.175304
    for frame in kept:
        image = Image.fromarray(frames[frame].permute(1, 2, 0).numpy())
        image.save(color / f"{frame}.png")
        image.save(rgb / f"{clock + frame / 30:.6f}.png")
        image.save(wide / f"41069021_{3051.384 + frame / 30:.3f}.png")
        (pose / f"{frame}.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for row in matrices[frame].tolist()))
    ground_truth = tmp_path / "groundtruth.txt"  # at 100 Hz, as TUM's motion capture
    stamps = torch.arange(0, 300, dtype=torch.float64) / 100
    along = (stamps * 30).round().long().clamp(max=89)
    write_tum_trajectory(ground_truth, clock + stamps, rotations[along], centers[along])
    world_to_camera = torch.linalg.inv(matrices)
    axis_angles = rotation_matrix_to_axis_angle(world_to_camera[:, :3, :3])
    traj = tmp_path / "lowres_wide.traj"
    traj.write_text("".join(f"{3051.384 + frame / 30:.6f} " + " ".join(f"{v:.9f}" for v in [*axis_angles[frame].tolist(),
                                                                                      *world_to_camera[frame, :3, 3].tolist()])
                            + "\n" for frame in range(90)))
    with open_video(color) as source:
        assert source.info.fps == pytest.approx(10.0) and source.frame_numbers([0, 1, 29]).tolist() == [0, 3, 87]
        assert source.frame_times([1]).tolist() == pytest.approx([0.1])
    seetrek = SeeTrek(interval=2)
    for video, poses in ((color, pose), (rgb, ground_truth), (wide, traj)):
        analysis = seetrek.analyze(video, poses=poses)
        numbers = torch.tensor(kept)[analysis.frame_indices]
        truth = torch.linalg.inv(matrices[0]) @ matrices[numbers]
        assert analysis.units == "metres"
        assert torch.allclose(analysis.positions.double(), truth[:, :3, 3], atol=1e-4)
        assert torch.allclose(analysis.rotations.double(), truth[:, :3, :3], atol=1e-4)


def test_objects_with_known_poses_come_out_in_metres(sample_objects, tmp_path):
    """The odometry's objects carried onto given poses: here the odometry's own path scaled to metres."""
    seetrek, analysis = sample_objects
    scale = 0.37
    matrices = torch.eye(4, dtype=torch.float64).repeat(analysis.num_frames, 1, 1)
    frames = analysis.frame_indices
    matrices[frames, :3, :3] = analysis.rotations.double()
    matrices[frames, :3, 3] = analysis.positions.double() * scale
    given = seetrek.analyze(SAMPLE, poses=matrices)
    assert given.units == "metres" and given.object_counts() == analysis.object_counts()
    for ours, theirs in zip(given.objects, analysis.objects):
        assert torch.allclose(ours.position, theirs.position * scale, atol=1e-3 * float(theirs.position.norm()) + 1e-4)


def test_bad_poses_fail_clearly_or_leave_frames_out(walk_poses, tmp_path):
    tum, matrices, scannet = walk_poses
    frames = torch.arange(0, 90, 8)
    times = frames.double() / 30.0
    late = tmp_path / "late.txt"
    late.write_text("\n".join(f"{100 + i / 30:.6f} 0 0 0 0 0 0 1" for i in range(90)))
    with pytest.raises(InputError, match="late.txt: no pose within"):
        sampled_poses(late, frames, times, 30.0, 90)
    rows = [line for line in tum.read_text().splitlines() if line.strip() and not line.startswith("#")]
    gap = tmp_path / "gap.txt"  # motion capture lost the camera for frames 30-50
    gap.write_text("\ufeff" + "\n".join(row for row in rows if not 30 / 30 <= float(row.split()[0]) <= 50 / 30))
    with pytest.warns(UserWarning, match="3 of 12 sampled frames have no finite rigid pose; they keep the last"), \
            pytest.warns(UserWarning, match="gap.txt: 3 of 12 sampled frames have no pose within 0.017 s"):
        rotations, centers, known = sampled_poses(gap, frames, times, 30.0, 90)  # the BOM of Windows' notepad
    assert known.tolist() == [frame not in (32, 40, 48) for frame in frames.tolist()]
    assert torch.isfinite(centers).all()
    short = tmp_path / "short.txt"
    short.write_text("\n".join(" ".join(row.split()[:7]) for row in rows))  # a TUM file without qw
    with pytest.raises(InputError, match=r"short.txt: not a TUM trajectory.*line 1 has 7 values, not 8"):
        sampled_poses(short, frames, times, 30.0, 90)
    every_10th = sampled_poses(matrices, torch.arange(0, 9), torch.arange(0, 9) / 3.0, 3.0, 9, torch.arange(0, 90, 10))
    truth = torch.linalg.inv(matrices[0]) @ matrices[::10]  # a pose per ScanNet frame for images of every 10th
    assert torch.allclose(every_10th[1].double(), truth[:, :3, 3], atol=1e-6)
    mixed = tmp_path / "mixed.traj"
    mixed.write_text("0.0 0 0 0 0 0 0\n0.1 0 0 0 0 0 0 1\n")  # an ARKitScenes line, then a TUM one
    with pytest.raises(InputError, match="mixed.traj: not a TUM trajectory.*line 2 has 8 values, not 7"):
        sampled_poses(mixed, frames, times, 30.0, 90)
    with pytest.raises(InputError, match="reach frame 88"):
        sampled_poses(matrices[:50], frames, times, 30.0, 90)
    with pytest.raises(InputError, match="no readable 4x4 pose at 200.txt"):
        sampled_poses(scannet, torch.tensor([0, 200]), torch.tensor([0.0, 6.7]), 30.0, 300)
    broken = matrices.clone()
    broken[16] = float("-inf")  # ScanNet's mark of a lost pose
    broken[24, :3, :3] *= 2  # not a rotation
    with pytest.warns(UserWarning, match="2 of 12 sampled frames have no finite rigid pose"):
        rotations, centers, known = sampled_poses(broken, frames, times, 30.0, 90)
    assert known.tolist() == [i not in (2, 3) for i in range(12)] and torch.isfinite(centers).all()
    assert torch.equal(centers[2], centers[1]) and torch.equal(centers[3], centers[1])
    with pytest.raises(InputError, match="none of the 12 sampled frames"):
        sampled_poses(torch.full((90, 4, 4), float("nan")), frames, times, 30.0, 90)


def test_prompt_lines_of_objects_follow_the_preset():
    preset = load_preset("default")
    text = build_prompt(torch.zeros(1, 3), [0], "q", preset,
                        [("cat", torch.tensor([0.5, 0.0, 1.0])), ("cat", torch.tensor([-0.5, 0.0, 1.0])),
                         ("cup", torch.tensor([0.0, 0.25, 0.75]))])
    assert text.endswith("cat 1: (0.50, 0.00, 1.00)\ncat 2: (-0.50, 0.00, 1.00)\ncup 1: (0.00, 0.25, 0.75)\nq")
    custom = {**preset, "prompt": {**preset["prompt"], "object_format": "{label}#{number} at {x:.1f},{y:.1f},{z:.1f}"}}
    assert "cup#1 at 0.0,0.2,0.8" in build_prompt(torch.zeros(1, 3), [0], None, custom, [("cup", torch.tensor([0.0, 0.25, 0.75]))])


def test_cli_objects_and_poses(built_detector, walk_video, walk_poses, tmp_path):
    tum, _, _ = walk_poses
    assert main([str(walk_video), "--out", str(tmp_path), "--interval", "8", "--objects", "--poses", str(tum)]) == 0
    saved = json.loads((tmp_path / "walk" / "analysis.json").read_text())
    assert saved["units"] == "metres" and saved["objects"] is not None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SystemExit):
            main([str(walk_video), str(walk_video), "--out", str(tmp_path), "--poses", str(tum)])
