"""Monocular visual odometry on Kornia: matching, essential-matrix RANSAC, cheirality, chained poses."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Optional

import torch
from kornia.feature import match_smnn
from kornia.geometry.epipolar import motion_from_essential_choose_solution
from kornia.geometry.ransac import RANSAC

__all__ = [
    "StepStatus",
    "RelativePose",
    "match_features",
    "relative_pose",
    "rotation_from_bearings",
    "rotation_ransac",
    "Odometry",
]


class StepStatus(enum.IntEnum):
    """How the pose of a sampled frame was obtained."""

    ESSENTIAL = 0  # rotation and translation direction from the essential matrix
    ROTATION = 1  # too little parallax for translation: rotation only, the camera centre holds
    HELD = 2  # too few matches or inliers (blank frame, cut, blur): the whole pose holds
    FIRST = 3  # the first frame defines the world


@dataclass
class RelativePose:
    """Motion of camera 2 relative to camera 1, ``X2 = R X1 + t``; ``t`` is unit length or zero."""

    rotation: torch.Tensor  # (3, 3)
    translation: torch.Tensor  # (3,)
    status: StepStatus
    num_matches: int
    num_inliers: int


def match_features(desc1: torch.Tensor, desc2: torch.Tensor, ratio: float, max_hamming: float) -> torch.Tensor:
    """Mutual nearest neighbours passing Lowe's ratio test and a Hamming bound.

    Args:
        desc1: (N1, D) +-1 descriptors; desc2: (N2, D).
        ratio: maximum ratio of the best to the second-best L2 distance.
        max_hamming: maximum Hamming distance as a fraction of D.

    Returns:
        (P, 2) long index pairs into desc1 and desc2.
    """
    if desc1.shape[0] < 2 or desc2.shape[0] < 2:
        return torch.zeros(0, 2, dtype=torch.long)
    dists, idxs = match_smnn(desc1, desc2, th=ratio)
    # for +-1 vectors, squared L2 distance is four times the Hamming distance
    keep = dists.flatten() ** 2 / 4 <= max_hamming * desc1.shape[1]
    return idxs[keep]


def rotation_from_bearings(b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Least-squares rotations with ``b2 ~ R b1`` (Kabsch) from unit bearings (..., P, 3) -> (..., 3, 3)."""
    u, _, vh = torch.linalg.svd(b2.transpose(-1, -2) @ b1)
    fix = torch.ones_like(u[..., 0, :])
    fix[..., 2] = torch.sign(torch.linalg.det(u @ vh))
    return (u * fix[..., None, :]) @ vh


def _rotation_residual_px(rotation: torch.Tensor, b1: torch.Tensor, b2: torch.Tensor, focal: float) -> torch.Tensor:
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
    samples = torch.randint(0, b1.shape[0], (hypotheses, 2), generator=generator)
    candidates = rotation_from_bearings(b1[samples], b2[samples])
    support = (_rotation_residual_px(candidates, b1, b2, focal) < threshold_px).sum(dim=1)
    best = candidates[support.argmax()]
    inliers = _rotation_residual_px(best, b1, b2, focal) < threshold_px
    if int(inliers.sum()) >= 3:
        best = rotation_from_bearings(b1[inliers], b2[inliers])
    return best, _rotation_residual_px(best, b1, b2, focal)


def _bearings(points: torch.Tensor, k_inv: torch.Tensor) -> torch.Tensor:
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)
    rays = homogeneous @ k_inv.T
    return rays / rays.norm(dim=1, keepdim=True)


def relative_pose(
    points1: torch.Tensor,
    points2: torch.Tensor,
    intrinsics: torch.Tensor,
    conf: dict[str, Any],
    ransac: RANSAC,
    generator: torch.Generator,
) -> RelativePose:
    """Relative pose from matched pixels with parallax and inlier gates.

    Args:
        points1, points2: (P, 2) matched pixel coordinates in the two frames.
        intrinsics: (3, 3) camera matrix at the resolution of the points.
        conf: thresholds, see :attr:`Odometry.default_conf`.
        ransac: a Kornia ``RANSAC(model_type="essential")`` with its threshold in normalised units.
        generator: random source of the rotation-only fit.

    Returns:
        The pose; HELD with identity when the gates fail (never NaN).
    """
    identity, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    num = points1.shape[0]
    if num < conf["min_matches"]:
        return RelativePose(identity, zero, StepStatus.HELD, num, 0)
    k = intrinsics.double()
    k_inv = torch.linalg.inv(k)
    x1, x2 = points1.double(), points2.double()
    n1 = (torch.cat([x1, torch.ones_like(x1[:, :1])], 1) @ k_inv.T)[:, :2]
    n2 = (torch.cat([x2, torch.ones_like(x2[:, :1])], 1) @ k_inv.T)[:, :2]
    essential, inliers = ransac(n1.float(), n2.float())
    num_inliers = int(inliers.sum())
    if num_inliers < conf["min_inliers"] or not torch.isfinite(essential).all():
        return RelativePose(identity, zero, StepStatus.HELD, num, num_inliers)
    # parallax gate: if a pure rotation explains the inliers to sub-pixel accuracy, the
    # translation direction of the essential matrix is noise
    b1, b2 = _bearings(x1[inliers], k_inv), _bearings(x2[inliers], k_inv)
    rotation, residual = rotation_ransac(
        b1, b2, float(k[0, 0]), conf["ransac_threshold_px"], conf["rotation_hypotheses"], generator
    )
    if residual.median() < conf["min_parallax_px"]:
        return RelativePose(rotation, zero, StepStatus.ROTATION, num, num_inliers)
    r, t, _, in_front = motion_from_essential_choose_solution(
        essential[None].double(), k[None], k[None], x1[None], x2[None], mask=inliers[None]
    )
    if int(in_front) < conf["min_inliers"] or not (torch.isfinite(r).all() and torch.isfinite(t).all()):
        return RelativePose(identity, zero, StepStatus.HELD, num, num_inliers)
    t = t.flatten()
    return RelativePose(r[0], t / t.norm(), StepStatus.ESSENTIAL, num, num_inliers)


class Odometry:
    """Chains relative poses of a stream of frames into camera-to-world poses.

    The world is the first frame's camera (x right, y down, z forward). Each frame is matched
    against the reference: the last frame whose pose was estimated. After ``max_held`` failures in a
    row the reference moves to the current frame so that a cut to a new scene recovers.

    ``update(keypoints (N, 2), descriptors (N, D))`` returns the frame's rotation (3, 3) camera-to-world,
    camera centre (3,) and :class:`StepStatus`.
    """

    default_conf: dict[str, Any] = {
        "ratio": 0.95,
        "max_hamming": 0.25,
        "min_matches": 30,
        "min_inliers": 20,
        "min_parallax_px": 0.5,
        "ransac_threshold_px": 1.0,
        "ransac_iterations": 8,
        "ransac_batch": 128,
        "rotation_hypotheses": 64,
        "max_held": 2,
        "seed": 0,
    }

    def __init__(self, intrinsics: torch.Tensor, **conf: Any) -> None:
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Odometry: unknown option(s) {sorted(unknown)}")
        self.conf = {**self.default_conf, **conf}
        self.intrinsics = intrinsics.double()
        c = self.conf
        self.ransac = RANSAC(
            "essential",
            inl_th=c["ransac_threshold_px"] / float(self.intrinsics[0, 0]),
            batch_size=c["ransac_batch"],
            max_iter=c["ransac_iterations"],
            seed=c["seed"],
        )
        self.rotation = torch.eye(3, dtype=torch.float64)
        self.center = torch.zeros(3, dtype=torch.float64)
        self._reference: Optional[tuple[torch.Tensor, torch.Tensor]] = None
        self._held = 0
        self._generator = torch.Generator().manual_seed(c["seed"])

    def update(self, keypoints: torch.Tensor, descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, StepStatus]:
        if self._reference is None:
            self._reference = (keypoints, descriptors)
            return self.rotation.clone(), self.center.clone(), StepStatus.FIRST
        ref_points, ref_desc = self._reference
        pairs = match_features(ref_desc, descriptors, self.conf["ratio"], self.conf["max_hamming"])
        step = relative_pose(ref_points[pairs[:, 0]], keypoints[pairs[:, 1]], self.intrinsics, self.conf, self.ransac, self._generator)
        if step.status == StepStatus.HELD:
            self._held += 1
            if self._held > self.conf["max_held"]:
                self._reference, self._held = (keypoints, descriptors), 0
            return self.rotation.clone(), self.center.clone(), step.status
        # X2 = R X1 + t  =>  camera-to-world R_w2 = R_w1 R^T and centre c2 = c1 - R_w1 R^T t
        world_from_new = self.rotation @ step.rotation.T
        self.center = self.center - world_from_new @ step.translation
        self.rotation = world_from_new
        self._reference, self._held = (keypoints, descriptors), 0
        return self.rotation.clone(), self.center.clone(), step.status
