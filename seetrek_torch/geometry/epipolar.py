"""Two-view geometry for odometry: batched 5-point RANSAC with a least-squares refit, rotation-only
fits, cheirality and triangulated depths (the Gauss-Newton polish is in :mod:`.pose_refinement`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from kornia.geometry.epipolar import find_essential, motion_from_essential_choose_solution, sampson_epipolar_distance

__all__ = [
    "EssentialFit",
    "essential_ransac",
    "translation_axes",
    "nearest_rotation",
    "rotation_from_bearings",
    "rotation_ransac",
    "rotation_residual_px",
    "pose_from_essential",
    "triangulate_depths",
]


@dataclass
class EssentialFit:
    """An essential matrix (3, 3) with ``x2^T E x1 = 0`` in normalised coordinates, its (P,) inliers and MSAC score."""

    matrix: torch.Tensor
    inliers: torch.Tensor
    score: float


def translation_axes(essentials: torch.Tensor) -> torch.Tensor:
    """Unit translation axes (..., 3) of essential matrices (..., 3, 3): ``t`` with ``t^T E = 0``, up to sign."""
    return torch.linalg.svd(essentials)[0][..., :, 2]


def _msac(candidates: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, threshold: float):
    """MSAC scores (C,) of essential candidates (C, 3, 3) on all points, and their Sampson errors (C, P)."""
    c = candidates.shape[0]
    error = sampson_epipolar_distance(n1.expand(c, -1, -1), n2.expand(c, -1, -1), candidates, squared=True)
    return (1 - (error / threshold**2).clamp(max=1)).sum(dim=1), error


def _best_scored(candidates: torch.Tensor, score: torch.Tensor, error: torch.Tensor, threshold: float) -> EssentialFit:
    """Of scored essential candidates (C, 3, 3), with their MSAC scores (C,) and errors (C, P), the best."""
    best = int(score.argmax())
    return EssentialFit(candidates[best], error[best] <= threshold**2, float(score[best]))


def _best_candidate(candidates: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, threshold: float) -> EssentialFit:
    """Of essential candidates (C, 3, 3), the one of best MSAC score on all points."""
    return _best_scored(candidates, *_msac(candidates, n1, n2, threshold), threshold)


def essential_ransac(
    n1: torch.Tensor,
    n2: torch.Tensor,
    threshold: float,
    generator: torch.Generator,
    batch: int = 16,
    max_rounds: int = 8,
    confidence: float = 0.999,
    rival_angle_deg: Optional[float] = None,
) -> tuple[Optional[EssentialFit], Optional[EssentialFit]]:
    """Robust essential matrix from normalised correspondences, and its best rival of another motion.

    Rounds of ``batch`` five-point samples are solved at once with Kornia's Nister solver and scored by
    MSAC on the Sampson distance; rounds stop once ``confidence`` is reached for the best inlier ratio.
    The winner is polished by a least-squares solve on its inliers (kept only if it scores better).

    With ``rival_angle_deg``, the rival is the best-scoring candidate whose translation axis lies more
    than that from the winner's (None: no rival is looked for, and none is returned). When most points
    lie on one plane, two motions explain them (the plane's two homography decompositions) and their
    scores differ by a few percent at most; which one wins the sampling is then chance, and only later
    views tell them apart.

    Args:
        n1, n2: (P, 2) normalised image coordinates ``K^-1 [u, v, 1]``, P >= 5.
        threshold: inlier threshold on the Sampson distance, in normalised units.
        generator: random source, for determinism.

    Returns:
        The fit and the rival; the fit is None when no candidate is finite, the rival when none is that
        far or none was asked for.
    """
    num = n1.shape[0]
    p1, p2 = n1.double()[None], n2.double()[None]
    best: Optional[EssentialFit] = None
    seen = []
    for round_ in range(max_rounds):
        samples = torch.rand(batch, num, generator=generator).argsort(dim=1)[:, :5]
        candidates = find_essential(p1[0][samples], p2[0][samples]).reshape(-1, 3, 3)
        candidates = candidates[torch.isfinite(candidates).flatten(1).all(dim=1)]
        if candidates.shape[0] == 0:
            continue
        scored = (candidates, *_msac(candidates, p1, p2, threshold))
        seen.append(scored)
        fit = _best_scored(*scored, threshold)
        if best is None or int(fit.inliers.sum()) > int(best.inliers.sum()):
            best = fit
        ratio = float(best.inliers.sum()) / num
        needed = math.log(1 - confidence) / math.log(max(1 - ratio**5, 1e-12))
        if (round_ + 1) * batch >= needed:
            break
    if best is None:
        return None, None
    best = _polished(best, p1, p2, threshold)
    if rival_angle_deg is None:
        return best, None
    axis, cosine = translation_axes(best.matrix), math.cos(math.radians(rival_angle_deg))

    def far(candidates: torch.Tensor) -> torch.Tensor:
        return (translation_axes(candidates) @ axis).abs() < cosine

    candidates, score, error = (torch.cat(parts) for parts in zip(*seen))
    others = far(candidates)
    if not others.any():
        return best, None
    rival = _best_scored(candidates[others], score[others], error[others], threshold)
    return best, _polished(rival, p1, p2, threshold, lambda refit: refit[far(refit)])


def _polished(fit: EssentialFit, p1: torch.Tensor, p2: torch.Tensor, threshold: float, keep=None) -> EssentialFit:
    """The fit or a least-squares solve on its inliers, whichever scores better; ``keep`` filters the solves."""
    if int(fit.inliers.sum()) <= 5:
        return fit
    refit = find_essential(p1[:, fit.inliers], p2[:, fit.inliers]).reshape(-1, 3, 3)
    refit = refit[torch.isfinite(refit).flatten(1).all(dim=1)]
    if keep is not None:
        refit = keep(refit)
    return _best_candidate(torch.cat([fit.matrix[None], refit]), p1, p2, threshold)


def nearest_rotation(matrix: torch.Tensor) -> torch.Tensor:
    """The rotation closest to each matrix (..., 3, 3) in the Frobenius norm (SVD, sign-corrected)."""
    u, _, vh = torch.linalg.svd(matrix)
    fix = torch.ones_like(u[..., 0, :])
    fix[..., 2] = torch.sign(torch.linalg.det(u @ vh))
    return (u * fix[..., None, :]) @ vh


def rotation_from_bearings(b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Least-squares rotations with ``b2 ~ R b1`` (Kabsch) from unit bearings (..., P, 3) -> (..., 3, 3)."""
    return nearest_rotation(b2.transpose(-1, -2) @ b1)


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
    # two distinct indices per hypothesis: the second is drawn from the others
    first = torch.randint(b1.shape[0], (hypotheses,), generator=generator)
    second = torch.randint(b1.shape[0] - 1, (hypotheses,), generator=generator)
    samples = torch.stack([first, second + (second >= first).long()], dim=1)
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
