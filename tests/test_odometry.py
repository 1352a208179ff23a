"""Odometry on real Kornia geometry: the Middlebury motorcycle pair and rendered sequences with known poses."""

import math
import platform
import sys

import pytest
import torch

from seetrek_torch.video.grey import grey_frames
from seetrek_torch.geometry.features import BinaryFeatures, _interior_response, detect_corners, harris_response
from seetrek_torch.geometry.matching import match_features
from seetrek_torch.geometry.odometry import Odometry, StepStatus

skdata = pytest.importorskip("skimage.data")


def rotation_angle_deg(r: torch.Tensor) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(r)) - 1) / 2))))


def angle_between_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    cos = float(a @ b / (a.norm() * b.norm()))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


@pytest.fixture(scope="module")
def features():
    return BinaryFeatures()


def test_features_shapes_and_binary_descriptors(features):
    img = torch.tensor(skdata.astronaut()).permute(2, 0, 1)[None]
    out = features(grey_frames(img.repeat(2, 1, 1, 1), (480, 480)))
    assert out["keypoints"].shape == (2, 1000, 2) and out["descriptors"].shape == (2, 1000, 256)
    assert set(out["descriptors"].unique().tolist()) == {-1.0, 1.0}
    assert out["mask"].all()
    # same image twice: every keypoint matches itself
    pairs = match_features(out["descriptors"][0], out["descriptors"][1], 0.95, 0.25)
    assert len(pairs) > 900 and bool((pairs[:, 0] == pairs[:, 1]).all())


@pytest.mark.parametrize("size", [(360, 480), (40, 50), (36, 48)])
def test_keypoints_read_a_response_equal_to_the_full_frames(size):
    # the response is computed on the frame less the border that detect_corners ignores; from the
    # border inwards it must be the full frame's, bit for bit (36x48 is too small to crop)
    grey = grey_frames(torch.tensor(skdata.astronaut()).permute(2, 0, 1)[None], size)
    border, radius = 18, 2
    inner = (..., slice(border, size[0] - border), slice(border, size[1] - border))
    full = harris_response(grey, 0.04, radius)
    assert torch.equal(_interior_response(grey, 0.04, radius, border)[inner], full[inner])
    assert torch.equal(detect_corners(_interior_response(grey, 0.04, radius, border), 300, 8, border)[0],
                       detect_corners(full, 300, 8, border)[0])


def test_blank_frame_has_no_keypoints(features):
    out = features(torch.full((1, 1, 120, 160), 0.5))
    assert not out["mask"].any()


def test_motorcycle_stereo_pair(features):
    """Real rectified stereo: R = I and the right camera sits along +x of the left one."""
    left, right, _ = skdata.stereo_motorcycle()
    frames = torch.stack([torch.tensor(left), torch.tensor(right)]).permute(0, 3, 1, 2)
    out = features(grey_frames(frames, tuple(frames.shape[-2:])))
    k = torch.tensor([[994.978, 0, 311.193], [0, 994.978, 254.877], [0, 0, 1]], dtype=torch.float64)
    odometry = Odometry(k)
    odometry.update(out["keypoints"][0], out["descriptors"][0])
    right_points = out["keypoints"][1].clone()
    right_points[:, 0] -= 31.086  # the right camera's principal point is 31.086 px further right
    rotation, center, status = odometry.update(right_points, out["descriptors"][1])
    assert status == StepStatus.TRACKED
    assert rotation_angle_deg(rotation) < 0.5
    assert angle_between_deg(center, torch.tensor([1.0, 0, 0], dtype=torch.float64)) < 3.0
    assert abs(float(center.norm()) - 1.0) < 1e-6  # unit-length step (scale="unit")


synthetic = pytest.importorskip("seetrek_torch.testing")
from seetrek_torch.geometry.intrinsics import default_intrinsics  # noqa: E402

SIZE = (480, 640)


def run_returned(features, rotations, centers, size=SIZE, **conf):
    """Odometry over rendered frames: the poses update() returned, and the trajectory after the last frame."""
    k = default_intrinsics(*size)
    frames = synthetic.render_room(rotations, centers, k.float(), size)
    found = features(grey_frames(frames, size))
    odometry = Odometry(k, **conf)
    returned = [odometry.update(found["keypoints"][i][found["mask"][i]], found["descriptors"][i][found["mask"][i]])
                for i in range(frames.shape[0])]
    return returned, odometry.trajectory()


def run_odometry(features, rotations, centers, size=SIZE):
    """The rotations (M, 3, 3), centres (M, 3) and statuses update() returned over rendered frames."""
    returned, _ = run_returned(features, rotations, centers, size)
    return torch.stack([p[0] for p in returned]), torch.stack([p[1] for p in returned]), [p[2] for p in returned]


def step_errors(gt_r, gt_c, est_r, est_c):
    """Per-step rotation error (deg) and translation-direction error (deg, where both moved)."""
    gt_r, gt_c = gt_r.double(), gt_c.double()
    rot, direction = [], []
    for i in range(1, len(gt_r)):
        rel_gt = gt_r[i - 1].T @ gt_r[i]
        rel_est = est_r[i - 1].T @ est_r[i]
        rot.append(rotation_angle_deg(rel_est.T @ rel_gt))
        d_gt, d_est = gt_r[i - 1].T @ (gt_c[i] - gt_c[i - 1]), est_r[i - 1].T @ (est_c[i] - est_c[i - 1])
        if d_est.norm() > 0:
            direction.append(angle_between_deg(d_est, d_gt))
    return torch.tensor(rot), torch.tensor(direction)


def test_rendered_hand_held_sequence(features):
    """Every 4th frame of a 30 fps hand-held walk: median errors < 1 deg (rotation), < 5 deg (direction)."""
    rotations, centers = synthetic.smooth_path(900)
    rotations, centers = rotations[:160:4], centers[:160:4]
    est_r, est_c, status = run_odometry(features, rotations, centers)
    assert torch.isfinite(est_c).all() and torch.isfinite(est_r).all()
    assert sum(s == StepStatus.TRACKED for s in status) >= 0.8 * (len(status) - 1)
    rot, direction = step_errors(rotations, centers, est_r, est_c)
    assert rot.median() < 1.0, rot
    assert direction.median() < 5.0, direction


def test_matcher_dtypes_give_the_same_poses(features, monkeypatch):
    """The per-CPU choice of the descriptor product's dtype changes time only: same statuses, same poses."""
    import seetrek_torch.geometry.matching as matching

    rotations, centers = synthetic.smooth_path(900)
    rotations, centers = rotations[:96:4], centers[:96:4]
    runs = []
    for dtype in (torch.bfloat16, torch.float32):
        monkeypatch.setattr(matching, "matcher_dtype", lambda dtype=dtype: dtype)
        runs.append(run_odometry(features, rotations, centers))
    (r1, c1, s1), (r2, c2, s2) = runs
    assert s1 == s2 and torch.equal(r1, r2) and torch.equal(c1, c2)


def test_kernel_choice_follows_the_cpu_and_the_switch(monkeypatch):
    from seetrek_torch.runtime import cpu
    from seetrek_torch.errors import ConfigError

    monkeypatch.delenv(cpu.KERNELS_ENV, raising=False)  # a --kernels avx2 benchmark run may have set it
    info = cpu.cpu_info()
    native = "amx_bf16" in info.flags or "avx512_bf16" in info.flags
    assert cpu.matcher_dtype() == (torch.bfloat16 if native else torch.float32)
    assert info.cores >= 1 and info.model
    if sys.platform == "linux" and platform.machine() == "x86_64":  # /proc/cpuinfo names them, as lscpu does
        assert isinstance(info.family, int) and isinstance(info.model_number, int)
    monkeypatch.setenv(cpu.KERNELS_ENV, "avx2")
    assert cpu.matcher_dtype() == torch.float32
    assert cpu.kernel_choices()["mode"] == "avx2"
    monkeypatch.setenv(cpu.KERNELS_ENV, "avx9")
    with pytest.raises(ConfigError, match="SEETREK_CPU_KERNELS"):
        cpu.matcher_dtype()


def test_rendered_pair_sideways_and_forward(features):
    base_r, base_c = synthetic.static_path(1, yaw_degrees=40.0, pitch_degrees=15.0)  # a corner: not one plane
    for offset in ([0.15, 0.0, 0.0], [0.0, 0.0, 0.2], [0.1, -0.05, 0.1]):
        centers = torch.cat([base_c, base_c + torch.tensor([offset])])
        rotations = base_r.repeat(2, 1, 1)
        est_r, est_c, status = run_odometry(features, rotations, centers)
        assert status[1] == StepStatus.TRACKED
        assert rotation_angle_deg(est_r[1]) < 1.0
        in_first_camera = base_r[0].double().T @ torch.tensor(offset, dtype=torch.float64)
        assert angle_between_deg(est_c[1], in_first_camera) < 5.0


def test_static_camera_gives_zero_translation_not_drift(features):
    rotations, centers = synthetic.static_path(6)
    est_r, est_c, status = run_odometry(features, rotations, centers, size=(240, 320))
    assert torch.isfinite(est_c).all()
    assert est_c.abs().max() == 0, "a static camera must not accumulate unit steps"
    assert all(s == StepStatus.ROTATION for s in status[1:])
    assert all(rotation_angle_deg(r) < 0.2 for r in est_r)


def test_pure_rotation_is_flagged_and_rotation_recovered(features):
    rotations, centers = synthetic.pan_path(10, sweep_degrees=18.0)
    est_r, est_c, status = run_odometry(features, rotations, centers)
    assert est_c.abs().max() == 0
    assert all(s == StepStatus.ROTATION for s in status[1:])
    rot, _ = step_errors(rotations, centers, est_r, est_c)
    assert rot.max() < 0.5


def test_blank_frames_hold_the_pose_and_recover(features):
    rotations, centers = synthetic.smooth_path(900)
    rotations, centers = rotations[:24:4], centers[:24:4]
    k = default_intrinsics(*SIZE)
    frames = synthetic.render_room(rotations, centers, k.float(), SIZE)
    frames[2] = 0  # a black frame in the middle
    found = features(grey_frames(frames, SIZE))
    odometry = Odometry(k)
    out = [odometry.update(found["keypoints"][i][found["mask"][i]], found["descriptors"][i][found["mask"][i]])
           for i in range(len(frames))]
    assert out[2][2] == StepStatus.HELD
    assert torch.equal(out[2][1], out[1][1]), "the pose holds on a blank frame"
    assert out[3][2] == StepStatus.TRACKED, "the next frame matches the last good one"
    assert all(torch.isfinite(o[1]).all() for o in out)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])  # every CPU's product, emulated or not
def test_matcher_equals_kornias_smnn_on_binary_descriptors(dtype):
    from kornia.feature import match_smnn

    g = torch.Generator().manual_seed(3)
    a = torch.where(torch.rand(400, 256, generator=g) < 0.5, 1.0, -1.0)
    order = torch.randperm(400, generator=g)
    b = a[order].clone()
    flips = torch.rand(400, 256, generator=g) < torch.linspace(0.0, 0.45, 400)[:, None]
    b[flips] *= -1  # from exact copies to near noise: some pass the ratio test, some not
    ours = match_features(a, b, 0.9, 1.0, dtype=dtype)
    _, theirs = match_smnn(a, b, 0.9)
    assert 50 < len(ours) < 400
    assert torch.equal(ours, theirs)
    # the Hamming bound drops the noisy half
    bounded = match_features(a, b, 0.9, 0.1, dtype=dtype)
    assert len(bounded) < len(ours) and bool((order[bounded[:, 1]] == bounded[:, 0]).all())


# A floor seen from above, with a dozen points off it: the near-planar view in which two camera motions
# explain two views almost equally (the plane's two homography decompositions).
FLOOR_K = torch.tensor([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]], dtype=torch.float64)


def floor_world(off_floor: int = 12):
    """World points (P, 3) on the floor y = 1.5 and off it, and a +-1 descriptor (P, 256) for each."""
    g = torch.Generator().manual_seed(0)
    floor = torch.stack([torch.rand(400, generator=g) * 8 - 4, torch.full((400,), 1.5),
                         torch.rand(400, generator=g) * 8 + 2], 1)
    off = torch.stack([torch.rand(off_floor, generator=g) * 4 - 2, torch.rand(off_floor, generator=g) * 2 - 1,
                       torch.rand(off_floor, generator=g) * 4 + 4], 1)
    points = torch.cat([floor, off]).double()
    return points, torch.where(torch.rand(points.shape[0], 256, generator=g) < 0.5, 1.0, -1.0)


def floor_path(frames: int = 24):
    """Camera-to-world rotation (3, 3), pitched 30 deg down, and centres (frames, 3): sideways, then forward."""
    pitch = math.radians(30)
    down = torch.tensor([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]],
                        dtype=torch.float64)
    steps = torch.tensor([[0.12, 0.0, 0.0]] * 8 + [[0.02, 0.04, 0.07]] * (frames - 9), dtype=torch.float64)
    return down.T, torch.cat([torch.zeros(1, 3, dtype=torch.float64), steps.cumsum(0)])


def run_on_floor(seed: int, **conf):
    """Odometry over the floor path with pixel noise (0.3 px): the poses update() returned, the trajectory,
    and the ground-truth centres in the first camera."""
    points, descriptors = floor_world()
    rotation, centers = floor_path()
    noise = torch.Generator().manual_seed(100 + seed)
    odometry = Odometry(FLOOR_K, seed=seed, **conf)
    returned = []
    for center in centers:
        camera = (points - center) @ rotation
        pixels = camera @ FLOOR_K.T
        jitter = torch.randn(points.shape[0], 2, generator=noise, dtype=torch.float64) * 0.3
        pixels = pixels[:, :2] / pixels[:, 2:] + jitter
        seen = (camera[:, 2] > 0.1) & (pixels >= 0).all(1) & (pixels[:, 0] < 640) & (pixels[:, 1] < 480)
        returned.append(odometry.update(pixels[seen].float(), descriptors[seen]))
    return returned, odometry.trajectory(), (centers - centers[0]) @ rotation


def worst_step_direction_deg(est_c: torch.Tensor, gt_c: torch.Tensor) -> float:
    steps = [(est_c[i] - est_c[i - 1], gt_c[i] - gt_c[i - 1]) for i in range(1, len(gt_c))]
    return max(angle_between_deg(est, gt) for est, gt in steps if est.norm() > 0)


def test_essential_rival_is_close_on_a_plane_and_far_behind_in_depth():
    from seetrek_torch.geometry.epipolar import essential_ransac, translation_axes

    g = torch.Generator().manual_seed(1)
    motion = torch.tensor([0.3, 0.0, 0.05], dtype=torch.float64)
    for planar in (True, False):
        xy = torch.rand(300, 2, generator=g, dtype=torch.float64) * 4 - 2
        z = 4 + 0.3 * xy[:, 1] if planar else 3 + torch.rand(300, generator=g, dtype=torch.float64) * 5
        points = torch.cat([xy, z[:, None]], 1)
        moved = points + motion
        n1, n2 = points[:, :2] / points[:, 2:], moved[:, :2] / moved[:, 2:]
        fit, rival = essential_ransac(n1, n2, 0.5 / 400, torch.Generator().manual_seed(0), rival_angle_deg=30.0)
        assert rival is not None
        axes = [translation_axes(fit.matrix), translation_axes(rival.matrix)]
        off = [min(angle_between_deg(axis, motion), angle_between_deg(-axis, motion)) for axis in axes]
        assert min(off) < 2 and max(off) > 30
        if planar:
            assert rival.score > 0.98 * fit.score  # a plane cannot tell the two motions apart
        else:
            assert off[0] < 2 and rival.score < 0.5 * fit.score


def test_near_planar_start_follows_both_motions_and_keeps_the_right_one():
    unsplit = [worst_step_direction_deg(run_on_floor(seed, rival_ratio=1.01)[1][1], run_on_floor(seed)[2])
               for seed in range(6)]
    assert max(unsplit) > 90, "the scene must be one where the two-view winner is sometimes the wrong motion"
    for seed in range(6):
        returned, (rotations, centers, status), truth = run_on_floor(seed)
        assert worst_step_direction_deg(centers, truth) < 10, seed
        assert torch.isfinite(centers).all() and status.shape == (len(truth),)
        if unsplit[seed] > 90:
            # update() gave the two-view winner's poses while both were followed; the trajectory has the kept one's
            frame = next(i for i, pose in enumerate(returned) if pose[2] == StepStatus.TRACKED)
            assert angle_between_deg(returned[frame][1], truth[frame]) > 60
            assert angle_between_deg(centers[frame], truth[frame]) < 10


# a placed centre is a multiple of the first step: the angle between them is rounding only, which acos
# turns into ~1e-6 degrees; a held or misplaced centre would be off by degrees
ON_THE_LINE_DEG = 1e-3


def test_trajectory_is_what_update_returned_without_a_split(features):
    rotations, centers = synthetic.smooth_path(900)
    returned, (est_r, est_c, status) = run_returned(features, rotations[:40:4], centers[:40:4], rival_ratio=1.01)
    assert torch.equal(est_r, torch.stack([p[0] for p in returned]))
    assert status.tolist() == [int(p[2]) for p in returned]
    first = status.tolist().index(StepStatus.TRACKED)
    assert torch.equal(est_c[first:], torch.stack([p[1] for p in returned[first:]]))
    # before it only the start's held centres may move, and only onto the first step
    assert all(float(p[1].abs().max()) == 0 for p in returned[:first])
    assert all(float(c.norm()) == 0 or angle_between_deg(c, est_c[first]) < ON_THE_LINE_DEG for c in est_c[:first])


def test_a_start_held_at_the_first_centre_is_placed_along_the_first_two_view_step(features):
    """A camera walking sideways from rest at 2 cm a frame: below 4 px of parallax each frame kept the first
    centre when update() returned it; the trajectory places those past 1 px along the first two-view step
    by their parallax, near where the camera was, and changes nothing else."""
    base_r, base_c = synthetic.static_path(1, yaw_degrees=40.0, pitch_degrees=15.0)  # a corner: not one plane
    walk = torch.arange(8, dtype=torch.float32)[:, None] * torch.tensor([[0.02, 0.0, 0.0]])
    returned, (est_r, est_c, status) = run_returned(features, base_r.repeat(8, 1, 1), base_c + walk)
    first = status.tolist().index(StepStatus.TRACKED)
    assert first >= 4, "the walk must start slower than the keyframe parallax"
    assert all(float(p[1].abs().max()) == 0 for p in returned[:first])
    assert torch.equal(est_c[first:], torch.stack([p[1] for p in returned[first:]]))
    assert torch.equal(est_r, torch.stack([p[0] for p in returned]))
    assert status.tolist() == [int(p[2]) for p in returned]
    placed = [i for i in range(1, first) if float(est_c[i].norm()) > 0]
    assert len(placed) >= first - 2, "every frame but the first, under 1 px, is placed"
    for i in placed:
        # the median misfit measures the baseline with noise: within 0.15 of the true share, where a held
        # centre is off by the whole share (0.5-0.75 here)
        assert abs(float(est_c[i].norm() / est_c[first].norm()) - i / first) < 0.15, i
        assert angle_between_deg(est_c[i], est_c[first]) < ON_THE_LINE_DEG


def _object_brought_nearer(scene_points: int, object_points: int, seed: int, **conf):
    """A still camera over a scene 6 m away while an object 1.5-1.8 m away is brought nearer over 12 frames.

    Returns:
        the last rotation (3, 3), centre (3,) and the 12 statuses.
    """
    g = torch.Generator().manual_seed(seed)
    background = torch.cat([torch.rand(scene_points, 2, generator=g, dtype=torch.float64) * 6 - 3,
                            torch.full((scene_points, 1), 6.0, dtype=torch.float64)], 1)
    thing = torch.cat([torch.rand(object_points, 2, generator=g, dtype=torch.float64) * 0.8 - 0.4,
                       1.5 + torch.rand(object_points, 1, generator=g, dtype=torch.float64) * 0.3], 1)
    count = scene_points + object_points
    descriptors = torch.where(torch.rand(count, 256, generator=g) < 0.5, 1.0, -1.0)
    noise = torch.Generator().manual_seed(seed + 1)
    odometry, statuses = Odometry(FLOOR_K, **conf), []
    for step in range(12):
        points = torch.cat([background, thing + torch.tensor([0.01 * step, 0.0, -0.04 * step], dtype=torch.float64)])
        pixels = points @ FLOOR_K.T
        pixels = pixels[:, :2] / pixels[:, 2:] + torch.randn(count, 2, generator=noise, dtype=torch.float64) * 0.2
        rotation, center, status = odometry.update(pixels.float(), descriptors)
        statuses.append(status)
    assert torch.isfinite(center).all()
    return rotation, center, statuses


def test_still_camera_with_an_object_moving_in_front_stays_put():
    """A still camera over a scene (40% of the matches) while an object close by (60%) is brought nearer: the
    object's matches alone would make a translation; the still part keeps the centre where it is. (An object
    moving across the view instead looks like a turn of the camera, which no two views can tell apart.)"""
    for still_share, moves in ((0.2, False), (1.01, True)):  # 1.01: the rule off, the camera "moves"
        # the rule for no motion at all off too: this is the rotation's rule alone
        rotation, center, statuses = _object_brought_nearer(160, 240, 4, still_share=still_share, unmoved_share=1.01)
        assert (center.norm() > 0) == moves, (still_share, center)
        if not moves:
            assert rotation_angle_deg(rotation) < 0.5 and statuses[-1] == StepStatus.ROTATION


def test_still_camera_behind_a_large_object_stays_put_and_unturned():
    """A still camera whose scene holds only a sixth of the matches, below ``still_share``, while an object
    close by is brought nearer: no motion at all fits that sixth (``unmoved_share``), so the pose stays
    at the keyframe's, unturned; with the rule off the object's matches make a translation."""
    for unmoved_share, spread, moves in ((0.1, 0.2, False), (1.01, 0.2, True), (0.1, 1.01, True)):
        # 1.01: that part of the rule off
        rotation, center, statuses = _object_brought_nearer(40, 200, 7, unmoved_share=unmoved_share,
                                                            unmoved_spread=spread)
        assert (center.norm() > 0) == moves, (unmoved_share, spread, center)
        if not moves:
            assert rotation_angle_deg(rotation) < 1e-6, rotation  # the keyframe's (the first frame's) pose
            assert StepStatus.TRACKED not in statuses


def test_a_still_overlay_does_not_stop_a_moving_camera():
    """A sixth of the matches on a burned-in caption (fixed pixels in a corner) while the camera walks sideways:
    no motion fits the caption, but it spreads over too few of the view's cells to be the scene."""
    g = torch.Generator().manual_seed(9)
    scene = torch.cat([torch.rand(200, 2, generator=g, dtype=torch.float64) * 4 - 2,
                       3 + torch.rand(200, 1, generator=g, dtype=torch.float64) * 3], 1)
    caption = torch.cat([20 + torch.rand(40, 1, generator=g, dtype=torch.float64) * 150,
                         445 + torch.rand(40, 1, generator=g, dtype=torch.float64) * 25], 1)
    descriptors = torch.where(torch.rand(240, 256, generator=g) < 0.5, 1.0, -1.0)
    noise = torch.Generator().manual_seed(10)
    odometry = Odometry(FLOOR_K)
    for step in range(12):
        seen = scene - torch.tensor([0.03 * step, 0.0, 0.0], dtype=torch.float64)  # the camera moves +x
        pixels = seen @ FLOOR_K.T
        pixels = torch.cat([pixels[:, :2] / pixels[:, 2:], caption])
        pixels = pixels + torch.randn(240, 2, generator=noise, dtype=torch.float64) * 0.2
        _, center, _ = odometry.update(pixels.float(), descriptors)
    assert torch.isfinite(center).all() and center.norm() > 0, center
    assert angle_between_deg(center, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)) < 10, center
