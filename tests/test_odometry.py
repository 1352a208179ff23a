"""Odometry on real Kornia geometry: the Middlebury motorcycle pair and rendered sequences with known poses."""

import math

import pytest
import torch

from seetrek_torch.analysis import grey_frames
from seetrek_torch.features import BinaryFeatures
from seetrek_torch.odometry import Odometry, StepStatus, match_features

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
    assert status == StepStatus.ESSENTIAL
    assert rotation_angle_deg(rotation) < 0.5
    assert angle_between_deg(center, torch.tensor([1.0, 0, 0], dtype=torch.float64)) < 3.0
    assert abs(float(center.norm()) - 1.0) < 1e-6  # unit-length step (scale="unit")
