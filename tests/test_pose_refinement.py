"""Gauss-Newton pose polish (seetrek_torch.geometry.pose_refinement) and the descriptor lookup at the image border."""

import math

import numpy as np
import pytest
import torch

from seetrek_torch.geometry.features import brief_pattern, describe, rotated_patterns
from seetrek_torch.geometry.epipolar import nearest_rotation
from seetrek_torch.geometry.pose_refinement import _median, _rodrigues, refine_pnp, refine_pose, sampson_inliers


def _rotation(x: float, y: float, z: float) -> torch.Tensor:
    """Rotation matrix of small Euler angles (radians), float64."""
    cx, sx, cy, sy, cz, sz = math.cos(x), math.sin(x), math.cos(y), math.sin(y), math.cos(z), math.sin(z)
    rx = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    rz = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    return rz @ ry @ rx


def _scene(seed: int = 0, count: int = 300):
    generator = torch.Generator().manual_seed(seed)
    points = torch.rand(count, 3, generator=generator, dtype=torch.float64) * torch.tensor([4.0, 3.0, 3.0]) - torch.tensor(
        [2.0, 1.5, -3.0]
    )
    rotation = _rotation(0.03, -0.08, 0.02)
    translation = torch.tensor([0.25, -0.05, 0.1], dtype=torch.float64)
    camera2 = points @ rotation.T + translation
    n1 = points[:, :2] / points[:, 2:]
    n2 = camera2[:, :2] / camera2[:, 2:]
    noise = 0.3 / 500  # 0.3 px at a 500 px focal length
    n1 = n1 + torch.randn(n1.shape, generator=generator, dtype=torch.float64) * noise
    n2 = n2 + torch.randn(n2.shape, generator=generator, dtype=torch.float64) * noise
    return points, rotation, translation, n1, n2


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    cosine = ((torch.trace(a.T @ b) - 1) / 2).clamp(-1, 1)
    return math.degrees(math.acos(float(cosine)))


def test_pnp_recovers_the_pose_from_no_motion_despite_outliers():
    points, rotation, translation, _, n2 = _scene()
    n2 = n2.clone()
    n2[::10] += 0.05  # every tenth observation 25 px off
    r, t, error = refine_pnp(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), points, n2)
    assert _angle_deg(r, rotation) < 0.05
    assert (t - translation).norm() < 0.01
    assert error.shape == (points.shape[0],)
    assert (error[::10] > 0.04).all() and error[1::10].median() < 1 / 500


def test_two_view_polish_reduces_a_perturbed_pose_to_the_true_one():
    _, rotation, translation, n1, n2 = _scene(seed=1)
    direction = translation / translation.norm()
    start_r = _rotation(0.01, 0.01, -0.01) @ rotation
    start_t = direction + torch.tensor([0.05, -0.05, 0.0], dtype=torch.float64)
    start_t = start_t / start_t.norm()
    r, t = refine_pose(start_r, start_t, n1, n2, iterations=10)
    assert t.norm().sub(1).abs() < 1e-9
    assert _angle_deg(r, rotation) < _angle_deg(start_r, rotation) / 5
    assert math.degrees(math.acos(float((t @ direction).clamp(-1, 1)))) < 1.0


def test_sampson_inliers_separate_epipolar_outliers():
    _, rotation, translation, n1, n2 = _scene(seed=2)
    n2 = n2.clone()
    n2[:30, 1] += 0.04  # 20 px off the epipolar line (mostly)
    inliers = sampson_inliers(rotation, translation * 3.0, n1, n2, threshold=2.0 / 500)
    assert inliers.dtype == torch.bool
    assert inliers[30:].float().mean() > 0.98
    assert inliers[:30].float().mean() < 0.2


def test_descriptors_near_the_border_sample_their_own_rows():
    """A keypoint at the border reads the edge-extended image, never the neighbouring row's pixels."""
    patterns = rotated_patterns(brief_pattern(256, 31, 0), 32)
    image = torch.rand(1, 1, 60, 80, generator=torch.Generator().manual_seed(3))
    keypoints = torch.tensor([[[2.0, 30.0], [77.0, 30.0], [40.0, 1.0]]])
    angles = torch.tensor([[0.3, 2.0, -1.0]])
    found = describe(image, keypoints, angles, patterns)
    which = torch.round(angles * (32 / (2 * math.pi))).long() % 32
    for k in range(3):
        offsets = patterns[which[0, k]]  # (D, 2, 2)
        x = (keypoints[0, k, 0].round().long() + offsets[..., 0]).clamp(0, 79)
        y = (keypoints[0, k, 1].round().long() + offsets[..., 1]).clamp(0, 59)
        values = image[0, 0, y, x]
        expected = torch.where(values[:, 0] < values[:, 1], 1.0, -1.0)
        assert torch.equal(found[0, k], expected)


@pytest.mark.parametrize("count", [1, 2, 3, 4, 101, 700])
def test_median_equals_numpys(count):
    values = np.random.default_rng(count).standard_normal(count) * 10.0 ** np.random.default_rng(0).integers(-6, 6)
    assert _median(values) == float(np.median(values))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.3, 3.0, 1e3, 1e9])
def test_rodrigues_stays_a_rotation_at_any_angle(angle):
    """A diverging Gauss-Newton step can propose a huge rotation vector: still a rotation, never NaN."""
    axis = np.array([0.48, -0.6, 0.64])
    rotation = _rodrigues(axis * angle)
    assert np.abs(rotation @ rotation.T - np.eye(3)).max() < 1e-12
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(rotation @ axis, axis, atol=1e-12)  # the axis is fixed


def test_nearest_rotation_projects_a_drifted_product_back_onto_so3():
    rotation = _rotation(0.4, -0.2, 1.1)
    drifted = rotation + 1e-4 * torch.randn(3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    projected = nearest_rotation(drifted)
    assert (projected @ projected.T - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-12
    assert torch.linalg.det(projected) == pytest.approx(1.0) and (projected - rotation).abs().max() < 1e-3
    reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.linalg.det(nearest_rotation(reflection)) == pytest.approx(1.0)
