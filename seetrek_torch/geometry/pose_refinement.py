"""Gauss-Newton polish of camera poses on inliers: two-view (Sampson error) and from known points (PnP).

The arithmetic runs in NumPy float64: each iteration is a chain of some fifty operations on a few hundred
points and 6 x 6 systems, where torch's per-call dispatch costs more than the work (a PnP solve takes
2.5 ms in torch and 1.1 ms in NumPy here). Inputs and outputs are torch tensors.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["refine_pose", "refine_pnp", "sampson_inliers", "sampson_score"]

_EPS = 1e-6  # central-difference step of the two-view Jacobian
_DAMPING = 1e-12  # keeps the normal equations solvable when a direction is unobserved


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    k = np.zeros((*v.shape[:-1], 3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -z, y, -x
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = z, -y, x
    return k


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector ``w`` (3,); exact near zero, orthonormal at any angle.

    Away from zero the formula uses the unit axis: with ``skew(w)`` itself, ``sin(t) / t`` and
    ``(1 - cos t) / t^2`` multiply entries of size ``t`` and ``t^2``, which loses orthonormality
    for the huge increments of a diverging Gauss-Newton step.
    """
    theta = math.sqrt(float(w @ w))
    if theta < 1e-8:
        k = _skew(w)
        return np.eye(3) + (1 - theta**2 / 6) * k + (0.5 - theta**2 / 24) * (k @ k)
    k = _skew(w / theta)
    return np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * (k @ k)


_AXES = np.eye(3)
# exp(+eps e_i) for i = 0, 1, 2, then exp(-eps e_i): the rotation perturbations of the Jacobian
_ROTATION_STEPS = np.stack([_rodrigues(step) for step in np.concatenate([np.eye(3), -np.eye(3)]) * _EPS])


def _homogeneous(points: torch.Tensor) -> np.ndarray:
    """(P, 2) tensor -> (P, 3) float64 array with a third coordinate of 1."""
    array = points.detach().double().cpu().numpy()
    return np.concatenate([array, np.ones((array.shape[0], 1))], axis=1)


def _array(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().double().cpu().numpy()


def _sampson(rotation: np.ndarray, direction: np.ndarray, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """Signed Sampson residuals (..., P) of poses (..., 3, 3), (..., 3) on homogeneous points (P, 3)."""
    e = _skew(direction) @ rotation
    line2 = h1 @ np.swapaxes(e, -1, -2)  # E x1
    line1 = h2 @ e  # E^T x2
    numerator = (h2 * line2).sum(-1)
    scale = np.sqrt((line2[..., 0] ** 2 + line2[..., 1] ** 2) + (line1[..., 0] ** 2 + line1[..., 1] ** 2))
    return numerator / np.maximum(scale, 1e-15)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, the same values at a tenth of its call overhead."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _tangent_basis(direction: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector ``direction``."""
    first = _cross(direction, _AXES[np.argmin(np.abs(direction))])
    first /= math.sqrt(float(first @ first))
    return np.stack([first, _cross(direction, first)], axis=1)


def _median(values: np.ndarray) -> float:
    """``np.median`` of a non-empty 1-D array, without its generic-reduction overhead (~3x faster here)."""
    half = values.shape[0] // 2
    if values.shape[0] % 2:
        return float(np.partition(values, half)[half])
    lower, upper = np.partition(values, (half - 1, half))[half - 1 : half + 1]
    return float((lower + upper) / 2)


def _cauchy_weights(norms: np.ndarray) -> np.ndarray:
    """Robust weights of residual norms, scaled by twice their median."""
    scale = max(_median(norms) * 2, 1e-12)
    return 1 / (1 + np.square(norms / scale))


def _solve_step(jacobian: np.ndarray, residual: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The weighted Gauss-Newton increment of residuals (M,) with Jacobian (M, D)."""
    jw = jacobian * weights[:, None]
    return np.linalg.solve(jw.T @ jacobian + _DAMPING * np.eye(jacobian.shape[1]), -(jw.T @ residual))


def refine_pose(
    rotation: torch.Tensor, direction: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, iterations: int = 5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton polish of a relative pose on inliers, minimising the Cauchy-weighted Sampson error.

    The pose has five degrees of freedom: a rotation increment and a tangent step of the unit
    translation. Jacobians are central differences, all evaluated in one batched call.

    Args:
        rotation: (3, 3); direction: (3,) unit, with ``X2 = R X1 + t``.
        n1, n2: (P, 2) normalised inlier coordinates.

    Returns:
        the refined rotation (3, 3) and unit direction (3,), float64.
    """
    h1, h2 = _homogeneous(n1), _homogeneous(n2)
    r, t = _array(rotation), _array(direction)
    residual = _sampson(r, t, h1, h2)
    for _ in range(iterations):
        basis = _tangent_basis(t)
        moved = t + np.concatenate([basis.T, -basis.T]) * _EPS
        rotations = np.concatenate([_ROTATION_STEPS @ r, np.broadcast_to(r, (4, 3, 3))])
        directions = np.concatenate([np.broadcast_to(t, (6, 3)), moved / np.linalg.norm(moved, axis=1, keepdims=True)])
        around = _sampson(rotations, directions, h1, h2)  # +w0 +w1 +w2 -w0 -w1 -w2 +d0 +d1 -d0 -d1
        jacobian = ((around[[0, 1, 2, 6, 7]] - around[[3, 4, 5, 8, 9]]) / (2 * _EPS)).T
        weights = _cauchy_weights(np.abs(residual))
        delta = _solve_step(jacobian, residual, weights)
        if not np.isfinite(delta).all():
            break
        new_r = _rodrigues(delta[:3]) @ r
        new_t = t + basis @ delta[3:]
        new_t /= np.linalg.norm(new_t)
        new_residual = _sampson(new_r, new_t, h1, h2)
        if (np.square(new_residual) * weights).sum() >= (np.square(residual) * weights).sum():
            break
        r, t, residual = new_r, new_t, new_residual
    return torch.from_numpy(r), torch.from_numpy(t)


def _project(rotation: np.ndarray, translation: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``R X + t`` (P, 3) and their normalised projections (P, 2)."""
    p = points @ rotation.T + translation
    return p, p[:, :2] / np.maximum(p[:, 2:], 1e-9)


def _projection_jacobian(uv: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(2P, 6) Jacobian of the projections (all u rows, then all v rows) under ``p -> exp(w) p + dt``."""
    u, v = uv[:, 0], uv[:, 1]
    inv_z = 1 / np.maximum(p[:, 2], 1e-9)
    zero = np.zeros_like(u)
    ju = np.stack([-u * v, 1 + u * u, -v, inv_z, zero, -u * inv_z], axis=1)
    jv = np.stack([-(1 + v * v), u * v, u, zero, inv_z, -v * inv_z], axis=1)
    return np.concatenate([ju, jv])


def refine_pnp(
    rotation: torch.Tensor, translation: torch.Tensor, points: torch.Tensor, n2: torch.Tensor, iterations: int = 8
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton pose from known 3D points: minimises the Cauchy-weighted reprojection error.

    The increment ``(w, dt)`` acts on the left, ``R X + t -> exp(w) (R X + t) + dt``, whose Jacobian
    on the normalised projection ``(u, v)`` has a closed form.

    Args:
        rotation: (3, 3), translation: (3,): the initial ``X2 = R X + t``.
        points: (P, 3) points in camera 1; n2: (P, 2) their normalised observations in camera 2.

    Returns:
        rotation (3, 3), translation (3,) and the final residual norms (P,) in normalised units, float64.
    """
    r, t = _array(rotation), _array(translation)
    x, observed = _array(points), _array(n2)
    p, uv = _project(r, t, x)
    residual = uv - observed
    for _ in range(iterations):
        squared = np.square(residual).sum(1)
        weights = _cauchy_weights(np.sqrt(squared))
        delta = _solve_step(_projection_jacobian(uv, p), residual.T.reshape(-1), np.concatenate([weights, weights]))
        if not np.isfinite(delta).all():
            break
        step = _rodrigues(delta[:3])
        new_r, new_t = step @ r, step @ t + delta[3:]
        new_p, new_uv = _project(new_r, new_t, x)
        new_residual = new_uv - observed
        if ((np.square(new_residual).sum(1) - squared) * weights).sum() >= 0:
            break
        r, t, p, uv, residual = new_r, new_t, new_p, new_uv, new_residual
        if float(np.linalg.norm(delta)) < 1e-7:  # converged far below pixel level
            break
    norms = np.sqrt(np.square(residual).sum(1))
    return torch.from_numpy(r), torch.from_numpy(t), torch.from_numpy(norms)


def _sampson_errors(
    rotation: torch.Tensor, translation: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor
) -> np.ndarray:
    """(P,) absolute Sampson distances of normalised correspondences (P, 2) to the pose's epipolar geometry."""
    t = _array(translation)
    direction = t / max(float(np.linalg.norm(t)), 1e-15)
    return np.abs(_sampson(_array(rotation), direction, _homogeneous(n1), _homogeneous(n2)))


def sampson_inliers(
    rotation: torch.Tensor, translation: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, threshold: float
) -> torch.Tensor:
    """(P,) bool: correspondences within ``threshold`` (normalised units) of the pose's epipolar geometry."""
    return torch.from_numpy(_sampson_errors(rotation, translation, n1, n2) <= threshold)


def sampson_score(
    rotation: torch.Tensor, translation: torch.Tensor, n1: torch.Tensor, n2: torch.Tensor, threshold: float
) -> float:
    """MSAC score of the pose on correspondences (P, 2): the sum of ``1 - min(d / threshold, 1)^2``."""
    return float((1 - np.minimum(_sampson_errors(rotation, translation, n1, n2) / threshold, 1) ** 2).sum())
