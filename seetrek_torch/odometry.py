"""Monocular visual odometry on Kornia: keyframe tracking, parallax gate, essential RANSAC, chained poses."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Optional

import torch
from kornia.feature import match_smnn

from .epipolar import essential_ransac, pose_from_essential, refine_pose, rotation_ransac, triangulate_depths

__all__ = ["StepStatus", "match_features", "Odometry", "SCALES"]

SCALES = ("relative", "unit")


class StepStatus(enum.IntEnum):
    """How the pose of a sampled frame was obtained."""

    ESSENTIAL = 0  # rotation and translation from the essential matrix against the keyframe
    ROTATION = 1  # too little parallax against the keyframe: rotation only, the centre holds
    HELD = 2  # too few matches or inliers (blank frame, cut, blur): the whole pose holds
    FIRST = 3  # the first frame defines the world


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


@dataclass
class _Keyframe:
    keypoints: torch.Tensor  # (N, 2) pixels
    descriptors: torch.Tensor  # (N, D)
    rotation: torch.Tensor  # (3, 3) camera-to-world
    center: torch.Tensor  # (3,)
    depths: torch.Tensor  # (N,) depth of each keypoint in world units, NaN when unknown
    matches: int = 0  # matches of the first frame tracked against this keyframe


class Odometry:
    """Chains the poses of a stream of frames into camera-to-world poses.

    The world is the first frame's camera (x right, y down, z forward). Each frame is matched against
    the current keyframe. If a pure rotation explains the matches (median misfit below
    ``min_parallax_px``) only the rotation is taken and the keyframe stays, so that parallax can build
    up; otherwise the essential matrix gives the motion and the frame becomes the keyframe.

    With ``scale="relative"`` each translation is scaled so that points triangulated against the
    previous keyframe keep their depth (the trajectory's shape reflects how far the camera moved);
    ``scale="unit"`` gives every translated step unit length, as in the paper.

    ``update(keypoints (N, 2), descriptors (N, D))`` returns the frame's rotation (3, 3) camera-to-world,
    camera centre (3,) and :class:`StepStatus`; never NaN.
    """

    default_conf: dict[str, Any] = {
        "scale": "relative",
        "ratio": 0.95,
        "max_hamming": 0.25,
        "min_matches": 30,
        "min_inliers": 20,
        "min_parallax_px": 1.0,
        "rekey_fraction": 0.5,
        "ransac_threshold_px": 0.5,
        "ransac_batch": 16,
        "ransac_rounds": 8,
        "rotation_hypotheses": 32,
        "refine_iterations": 5,
        "min_triangulation_deg": 0.5,
        "min_scale_points": 8,
        "max_held": 2,
        "seed": 0,
    }

    def __init__(self, intrinsics: torch.Tensor, **conf: Any) -> None:
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Odometry: unknown option(s) {sorted(unknown)}")
        self.conf = {**self.default_conf, **conf}
        if self.conf["scale"] not in SCALES:
            raise ValueError(f"Odometry: scale must be one of {SCALES}, got {self.conf['scale']!r}")
        self.intrinsics = intrinsics.double()
        self._k_inv = torch.linalg.inv(self.intrinsics)
        self._focal = float(self.intrinsics[0, 0])
        self._generator = torch.Generator().manual_seed(self.conf["seed"])
        self._keyframe: Optional[_Keyframe] = None
        self._rotation = torch.eye(3, dtype=torch.float64)
        self._center = torch.zeros(3, dtype=torch.float64)
        self._step_length = 1.0
        self._held = 0

    def _bearings(self, points: torch.Tensor) -> torch.Tensor:
        rays = torch.cat([points.double(), torch.ones_like(points[:, :1], dtype=torch.float64)], 1) @ self._k_inv.T
        return rays / rays.norm(dim=1, keepdim=True)

    def _new_keyframe(self, keypoints, descriptors, depths: Optional[torch.Tensor] = None) -> None:
        if depths is None:
            depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        self._keyframe = _Keyframe(keypoints, descriptors, self._rotation, self._center, depths)

    def _result(self, status: StepStatus) -> tuple[torch.Tensor, torch.Tensor, StepStatus]:
        return self._rotation.clone(), self._center.clone(), status

    def _hold(self, keypoints, descriptors) -> tuple[torch.Tensor, torch.Tensor, StepStatus]:
        self._held += 1
        if self._held > self.conf["max_held"]:
            # a cut to a new scene: start over from here, the pose continues where it was
            self._new_keyframe(keypoints, descriptors)
            self._held = 0
        return self._result(StepStatus.HELD)

    def update(self, keypoints: torch.Tensor, descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, StepStatus]:
        c = self.conf
        if self._keyframe is None:
            self._new_keyframe(keypoints, descriptors)
            return self._result(StepStatus.FIRST)
        kf = self._keyframe
        pairs = match_features(kf.descriptors, descriptors, c["ratio"], c["max_hamming"])
        if pairs.shape[0] < c["min_matches"]:
            return self._hold(keypoints, descriptors)
        self._held = 0
        b1, b2 = self._bearings(kf.keypoints[pairs[:, 0]]), self._bearings(keypoints[pairs[:, 1]])
        rotation, residual = rotation_ransac(b1, b2, self._focal, c["ransac_threshold_px"], c["rotation_hypotheses"], self._generator)
        if residual.median() < c["min_parallax_px"]:
            return self._rotation_step(rotation, pairs.shape[0], keypoints, descriptors)
        return self._essential_step(pairs, b1, b2, keypoints, descriptors)

    def _rotation_step(self, rotation, num_matches, keypoints, descriptors):
        kf = self._keyframe
        kf.matches = kf.matches or num_matches
        self._rotation = kf.rotation @ rotation.T
        self._center = kf.center.clone()
        if num_matches < self.conf["rekey_fraction"] * kf.matches:
            # the view is leaving the keyframe (a pan): move the keyframe, depths are lost
            self._new_keyframe(keypoints, descriptors)
        return self._result(StepStatus.ROTATION)

    def _essential_step(self, pairs, b1, b2, keypoints, descriptors):
        c, kf = self.conf, self._keyframe
        n1, n2 = b1[:, :2] / b1[:, 2:], b2[:, :2] / b2[:, 2:]
        fit = essential_ransac(n1, n2, c["ransac_threshold_px"] / self._focal, self._generator, c["ransac_batch"], c["ransac_rounds"])
        if fit is None or int(fit.inliers.sum()) < c["min_inliers"]:
            return self._hold(keypoints, descriptors)
        inliers = fit.inliers
        x1, x2 = kf.keypoints[pairs[inliers, 0]], keypoints[pairs[inliers, 1]]
        rotation, direction, in_front = pose_from_essential(fit.matrix, self.intrinsics, x1, x2)
        if in_front < c["min_inliers"] // 2 or not (torch.isfinite(rotation).all() and torch.isfinite(direction).all()):
            return self._hold(keypoints, descriptors)
        rotation, direction = refine_pose(rotation, direction, n1[inliers], n2[inliers], c["refine_iterations"])
        z1, z2 = triangulate_depths(b1[inliers], b2[inliers], rotation, direction, c["min_triangulation_deg"])
        length = self._scale(kf.depths[pairs[inliers, 0]], z1)
        world_from_new = kf.rotation @ rotation.T
        self._rotation = world_from_new
        self._center = kf.center - world_from_new @ (direction * length)
        depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        depths[pairs[inliers, 1]] = z2 * length
        self._new_keyframe(keypoints, descriptors, depths)
        return self._result(StepStatus.ESSENTIAL)

    def _scale(self, known_depths: torch.Tensor, unit_depths: torch.Tensor) -> float:
        """Length of this step: the median ratio of known keyframe depths to this pair's unit-baseline ones."""
        if self.conf["scale"] == "unit":
            return 1.0
        ratio = known_depths / unit_depths
        ratio = ratio[torch.isfinite(ratio)]
        if ratio.numel() >= self.conf["min_scale_points"]:
            self._step_length = float(ratio.median())
        # too few shared points (first step, after a pan or a cut): keep the last step's length
        return self._step_length
