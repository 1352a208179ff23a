"""Two-view geometry for odometry: batched 5-point RANSAC with a least-squares polish, rotation-only
fits, cheirality and triangulated depths."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from kornia.geometry.epipolar import find_essential, motion_from_essential_choose_solution, sampson_epipolar_distance

__all__ = [
    "EssentialFit",
    "essential_ransac",
    "rotation_from_bearings",
    "rotation_ransac",
    "rotation_residual_px",
    "pose_from_essential",
    "triangulate_depths",
    "refine_pose",
    "refine_pnp",
    "sampson_inliers",
]


@dataclass
class EssentialFit:
    """An essential matrix (3, 3) with ``x2^T E x1 = 0`` in normalised coordinates, and its (P,) inliers."""

    matrix: torch.Tensor
    inliers: torch.Tensor


def _best_candidate(candidates: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, threshold: float):
    """Of essential candidates (C, 3, 3), the one of best MSAC score on all points, and its inliers."""
    c = candidates.shape[0]
    error = sampson_epipolar_distance(n1.expand(c, -1, -1), n2.expand(c, -1, -1), candidates, squared=True)
    score = (1 - (error / threshold**2).clamp(max=1)).sum(dim=1)
    best = int(score.argmax())
    return candidates[best], error[best] <= threshold**2


def essential_ransac(
    n1: torch.Tensor,
    n2: torch.Tensor,
    threshold: float,
    generator: torch.Generator,
    batch: int = 16,
    max_rounds: int = 8,
    confidence: float = 0.999,
) -> Optional[EssentialFit]:
    """Robust essential matrix from normalised correspondences.

    Rounds of ``batch`` five-point samples are solved at once with Kornia's Nister solver and scored by
    MSAC on the Sampson distance; rounds stop once ``confidence`` is reached for the best inlier ratio.
    The winner is polished by a least-squares solve on its inliers (kept only if it scores better).

    Args:
        n1, n2: (P, 2) normalised image coordinates ``K^-1 [u, v, 1]``, P >= 5.
        threshold: inlier threshold on the Sampson distance, in normalised units.
        generator: random source, for determinism.

    Returns:
        The fit, or None when no candidate is finite.
    """
    num = n1.shape[0]
    p1, p2 = n1.double()[None], n2.double()[None]
    best: Optional[EssentialFit] = None
    for round_ in range(max_rounds):
        samples = torch.rand(batch, num, generator=generator).argsort(dim=1)[:, :5]
        candidates = find_essential(p1[0][samples], p2[0][samples]).reshape(-1, 3, 3)
        candidates = candidates[torch.isfinite(candidates).flatten(1).all(dim=1)]
        if candidates.shape[0] == 0:
            continue
        matrix, inliers = _best_candidate(candidates, p1, p2, threshold)
        if best is None or int(inliers.sum()) > int(best.inliers.sum()):
            best = EssentialFit(matrix, inliers)
        ratio = float(best.inliers.sum()) / num
        needed = math.log(1 - confidence) / math.log(max(1 - ratio**5, 1e-12))
        if (round_ + 1) * batch >= needed:
            break
    if best is None:
        return None
    if int(best.inliers.sum()) > 5:
        refit = find_essential(p1[:, best.inliers], p2[:, best.inliers]).reshape(-1, 3, 3)
        refit = torch.cat([best.matrix[None], refit[torch.isfinite(refit).flatten(1).all(dim=1)]])
        matrix, inliers = _best_candidate(refit, p1, p2, threshold)
        best = EssentialFit(matrix, inliers)
    return best


def rotation_from_bearings(b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Least-squares rotations with ``b2 ~ R b1`` (Kabsch) from unit bearings (..., P, 3) -> (..., 3, 3)."""
    u, _, vh = torch.linalg.svd(b2.transpose(-1, -2) @ b1)
    fix = torch.ones_like(u[..., 0, :])
    fix[..., 2] = torch.sign(torch.linalg.det(u @ vh))
    return (u * fix[..., None, :]) @ vh


def rotation_residual_px(rotation: torch.Tensor, b1: torch.Tensor, b2: torch.Tensor, focal: float) -> torch.Tensor:
    """Angular misfit of ``b2 ~ R b1`` in pixels: rotation (..., 3, 3), bearings (P, 3) -> (..., P)."""
    predicted = b1 @ rotation.transpose(-1, -2)
    return torch.linalg.cross(predicted, b2.expand_as(predicted)).norm(dim=-1) * focal


def rotation_ransac(
    b1: torch.Tensor, b2: torch.Tensor, focal: float, threshold_px: float, hypotheses: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust pure-rotation fit: batched two-point Kabsch hypotheses, then a refit on the inliers.

    Args:
        b1, b2: (P, 3) unit bearings of matched points, P >= 2.
        focal: focal length in pixels, to express the threshold in pixels.
        threshold_px: inlier threshold.
        hypotheses: number of two-point samples scored at once.
        generator: random source, for determinism.

    Returns:
        rotation (3, 3) and residuals (P,) in pixels.
    """
    samples = torch.rand(hypotheses, b1.shape[0], generator=generator).argsort(dim=1)[:, :2]
    candidates = rotation_from_bearings(b1[samples], b2[samples])
    support = (rotation_residual_px(candidates, b1, b2, focal) < threshold_px).sum(dim=1)
    best = candidates[support.argmax()]
    inliers = rotation_residual_px(best, b1, b2, focal) < threshold_px
    if int(inliers.sum()) >= 3:
        best = rotation_from_bearings(b1[inliers], b2[inliers])
    return best, rotation_residual_px(best, b1, b2, focal)


def pose_from_essential(
    essential: torch.Tensor, intrinsics: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor, max_points: int = 128
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The decomposition of ``essential`` that puts the points in front of both cameras (Kornia).

    Args:
        essential: (3, 3); intrinsics: (3, 3); x1, x2: (P, 2) inlier pixels.
        max_points: the cheirality vote uses at most this many evenly spaced inliers (its cost is
            linear in the points and the majority is decided long before all of them).

    Returns:
        rotation (3, 3), unit translation (3,) with ``X2 = R X1 + t``, and the number of voting
        points in front of both cameras.
    """
    step = max(1, x1.shape[0] // max_points)
    k = intrinsics.double()[None]
    r, t, _, in_front = motion_from_essential_choose_solution(
        essential.double()[None], k, k, x1[::step].double()[None], x2[::step].double()[None]
    )
    t = t.flatten()
    return r[0], t / t.norm().clamp(min=1e-12), int(in_front)


def triangulate_depths(
    b1: torch.Tensor, b2: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, min_angle_deg: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths of matched bearings in both cameras by the midpoint method, for ``X2 = R X1 + t``.

    Args:
        b1, b2: (P, 3) unit bearings in cameras 1 and 2.
        rotation: (3, 3); translation: (3,), at the scale the depths should have.
        min_angle_deg: points whose rays meet at a smaller angle get NaN (depth is ill-conditioned).

    Returns:
        depth along z in camera 1 (P,) and in camera 2 (P,); NaN where invalid or behind a camera.
    """
    d2 = b2 @ rotation  # camera-2 rays in camera-1 coordinates
    c2 = -rotation.T @ translation  # camera-2 centre in camera 1
    # minimise |l1 d1 - (c2 + l2 d2)|: the 2x2 normal equations per point
    a = (b1 * d2).sum(dim=1)
    e1, e2 = b1 @ c2, d2 @ c2
    denom = 1 - a**2
    l1 = (e1 - a * e2) / denom.clamp(min=1e-12)
    l2 = (a * e1 - e2) / denom.clamp(min=1e-12)
    angle_ok = denom > math.sin(math.radians(min_angle_deg)) ** 2
    valid = angle_ok & (l1 > 0) & (l2 > 0)
    point1 = l1[:, None] * b1
    z1 = point1[:, 2]
    z2 = (point1 @ rotation.T + translation)[:, 2]
    nan = torch.full_like(z1, float("nan"))
    return torch.where(valid & (z1 > 0), z1, nan), torch.where(valid & (z2 > 0), z2, nan)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape[:-1], 3, 3)


def _so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3); exact near zero."""
    theta = w.norm(dim=-1, keepdim=True)[..., None]
    k = _skew(w)
    small = theta < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta**2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta**2 / 24, (1 - torch.cos(safe)) / safe**2)
    return torch.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def _sampson(rotation: torch.Tensor, direction: torch.Tensor, h1: torch.Tensor, h2: torch.Tensor) -> torch.Tensor:
    """Signed Sampson residuals (..., P) of poses (..., 3, 3), (..., 3) on homogeneous points (P, 3)."""
    e = _skew(direction) @ rotation
    line2 = h1 @ e.transpose(-1, -2)  # E x1
    line1 = h2 @ e  # E^T x2
    numerator = (h2 * line2).sum(-1)
    return numerator / (line2[..., :2].square().sum(-1) + line1[..., :2].square().sum(-1)).sqrt().clamp(min=1e-15)


def refine_pose(
    rotation: torch.Tensor, direction: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, iterations: int = 5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton polish of a relative pose on inliers, minimising the Sampson error.

    The pose has five degrees of freedom: a rotation increment and a tangent step of the unit
    translation. Jacobians are central differences, all evaluated in one batched call.

    Args:
        rotation: (3, 3); direction: (3,) unit, with ``X2 = R X1 + t``.
        n1, n2: (P, 2) normalised inlier coordinates.

    Returns:
        the refined rotation (3, 3) and unit direction (3,).
    """
    h1 = torch.cat([n1.double(), torch.ones_like(n1[:, :1], dtype=torch.float64)], 1)
    h2 = torch.cat([n2.double(), torch.ones_like(n2[:, :1], dtype=torch.float64)], 1)
    r, t = rotation.double(), direction.double()
    eps = 1e-6
    steps = torch.cat([torch.eye(5, dtype=torch.float64), -torch.eye(5, dtype=torch.float64)]) * eps
    for _ in range(iterations):
        basis = torch.linalg.svd(t[None]).Vh[1:].T  # (3, 2), orthogonal to t

        def perturbed(delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            new_r = _so3_exp(delta[..., :3]) @ r
            new_t = t + delta[..., 3:] @ basis.T
            return new_r, new_t / new_t.norm(dim=-1, keepdim=True)

        residual = _sampson(r, t, h1, h2)
        around = _sampson(*perturbed(steps), h1, h2)
        jacobian = ((around[:5] - around[5:]) / (2 * eps)).T  # (P, 5)
        # Cauchy weights keep a few bad inliers from steering the polish
        scale = residual.abs().median().clamp(min=1e-12) * 2
        w = 1 / (1 + (residual / scale) ** 2)
        jw = jacobian * w[:, None]
        delta = torch.linalg.lstsq(jw.T @ jacobian + 1e-12 * torch.eye(5, dtype=torch.float64), -(jw.T @ residual)).solution
        if not torch.isfinite(delta).all():
            break
        new_r, new_t = perturbed(delta)
        if (_sampson(new_r, new_t, h1, h2).square() * w).sum() >= (residual.square() * w).sum():
            break
        r, t = new_r, new_t
    return r, t


def _reprojection(rotation: torch.Tensor, translation: torch.Tensor, points: torch.Tensor, n2: torch.Tensor):
    """Residuals (P, 2) of ``pi(R X + t) - x2`` and the camera-frame points (P, 3)."""
    p = points @ rotation.T + translation
    return p[:, :2] / p[:, 2:].clamp(min=1e-9) - n2, p


def refine_pnp(
    rotation: torch.Tensor, translation: torch.Tensor, points: torch.Tensor, n2: torch.Tensor, iterations: int = 8
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton pose from known 3D points: minimises the robust reprojection error.

    Args:
        rotation: (3, 3), translation: (3,): the initial ``X2 = R X + t``.
        points: (P, 3) points in camera 1; n2: (P, 2) their normalised observations in camera 2.

    Returns:
        rotation (3, 3), translation (3,) and the final residual norms (P,) in normalised units.
    """
    r, t = rotation.double(), translation.double()
    x, n2 = points.double(), n2.double()
    for _ in range(iterations):
        residual, p = _reprojection(r, t, x, n2)
        z = p[:, 2].clamp(min=1e-9)
        # d pi / d p, (P, 2, 3); a left rotation increment moves p by -[R X]_x w
        d_pi = torch.zeros(p.shape[0], 2, 3, dtype=torch.float64)
        d_pi[:, 0, 0] = d_pi[:, 1, 1] = 1 / z
        d_pi[:, :, 2] = -p[:, :2] / z[:, None] ** 2
        jacobian = torch.cat([d_pi @ -_skew(p - t), d_pi], dim=2).reshape(-1, 6)
        norms = residual.norm(dim=1)
        scale = norms.median().clamp(min=1e-9) * 2
        w = (1 / (1 + (norms / scale) ** 2)).repeat_interleave(2)
        flat = residual.reshape(-1)
        jw = jacobian * w[:, None]
        delta = torch.linalg.lstsq(jw.T @ jacobian + 1e-12 * torch.eye(6, dtype=torch.float64), -(jw.T @ flat)).solution
        if not torch.isfinite(delta).all():
            break
        new_r, new_t = _so3_exp(delta[:3]) @ r, t + delta[3:]
        new_residual, _ = _reprojection(new_r, new_t, x, n2)
        if (new_residual.reshape(-1).square() * w).sum() >= (flat.square() * w).sum():
            break
        r, t = new_r, new_t
        if float(delta.norm()) < 1e-7:  # converged far below pixel level
            break
    return r, t, _reprojection(r, t, x, n2)[0].norm(dim=1)


def sampson_inliers(
    rotation: torch.Tensor, translation: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, threshold: float
) -> torch.Tensor:
    """(P,) bool: correspondences within ``threshold`` (normalised units) of the pose's epipolar geometry."""
    h1 = torch.cat([n1.double(), torch.ones_like(n1[:, :1], dtype=torch.float64)], 1)
    h2 = torch.cat([n2.double(), torch.ones_like(n2[:, :1], dtype=torch.float64)], 1)
    direction = translation.double() / translation.double().norm().clamp(min=1e-15)
    return _sampson(rotation.double(), direction, h1, h2).abs() <= threshold
