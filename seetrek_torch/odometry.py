"""Monocular visual odometry on Kornia: keyframe tracking, parallax gate, essential RANSAC, chained poses."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Optional

import torch
import torch.nn.functional as F

from .epipolar import essential_ransac, nearest_rotation, pose_from_essential, rotation_ransac, triangulate_depths
from .pose_refinement import refine_pnp, refine_pose, sampson_inliers

__all__ = ["StepStatus", "match_features", "Odometry", "SCALES"]

SCALES = ("relative", "unit")


class StepStatus(enum.IntEnum):
    """How the pose of a sampled frame was obtained."""

    TRACKED = 0  # full pose: essential matrix, or the keyframe's 3D points (PnP), against the keyframe
    ROTATION = 1  # too little parallax against the keyframe: rotation only, the centre holds
    HELD = 2  # too few matches or inliers (blank frame, cut, blur): the whole pose holds
    FIRST = 3  # the first frame defines the world


def match_features(desc1: torch.Tensor, desc2: torch.Tensor, ratio: float, max_hamming: float) -> torch.Tensor:
    """Mutual nearest neighbours passing Lowe's ratio test both ways and a Hamming bound.

    The matches of Kornia's ``match_smnn`` (tested against it), computed from one bfloat16 product:
    for +-1 descriptors the dot products are even integers of at most D = 256 in size, exact in bfloat16,
    and ``|a - b|^2 = 2 D - 2 a.b``. Kornia's matcher sorts full distance rows with ``topk`` and costs
    ~15 ms for 700 x 700 descriptors here; max passes over the product in int16, with the best entries
    masked in place for the second best, cost ~1.5 ms (~1.9 in float32).

    Args:
        desc1: (N1, D) +-1 descriptors; desc2: (N2, D).
        ratio: maximum ratio of the nearest to the second-nearest L2 distance, in both directions.
        max_hamming: maximum Hamming distance as a fraction of D.

    Returns:
        (P, 2) long index pairs into desc1 and desc2.
    """
    if desc1.shape[0] < 2 or desc2.shape[0] < 2:
        return torch.zeros(0, 2, dtype=torch.long)
    dim = desc1.shape[1]
    # oneDNN compiles and caches a bfloat16 kernel per matrix shape (~1 MB each, 1 GB over a video whose
    # keypoint counts vary); padding to a multiple of 128 rows keeps the shapes few, and padding rows
    # do not change the other entries of the product
    n1, n2 = desc1.shape[0], desc2.shape[0]
    size = -(-max(n1, n2) // 128) * 128
    padded1 = F.pad(desc1.bfloat16(), (0, 0, 0, size - n1))
    padded2 = F.pad(desc2.bfloat16(), (0, 0, 0, size - n2))
    # int16 holds the products exactly, and its reductions take half to two thirds of float32's time
    similarity = (padded1 @ padded2.T)[:n1, :n2].to(torch.int16)
    rows, cols = torch.arange(desc1.shape[0]), torch.arange(desc2.shape[0])
    best1, nearest2 = similarity.max(dim=1)
    best2, nearest1 = similarity.max(dim=0)
    lowest = torch.iinfo(torch.int16).min
    similarity[rows, nearest2] = lowest
    second1 = similarity.amax(dim=1)
    similarity[rows, nearest2] = best1
    similarity[nearest1, cols] = lowest
    second2 = similarity.amax(dim=0)
    best1, second1, best2, second2 = best1.float(), second1.float(), best2.float(), second2.float()

    def passes(best: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        # ratio test on distances, squared on both sides: d_best^2 <= ratio^2 d_second^2
        return (dim - best) <= ratio**2 * (dim - second)

    keep = (nearest1[nearest2] == rows) & passes(best1, second1) & passes(best2, second2)[nearest2]
    keep &= (dim - best1) / 2 <= max_hamming * dim  # Hamming distance = (D - a.b) / 2
    return torch.stack([rows[keep], nearest2[keep]], dim=1)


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
    the current keyframe:

    - if the keyframe has points of known depth, the pose comes from them (robust Gauss-Newton PnP,
      started from the last pose and from no motion, the better kept); they fix the scale and
      resolve the rotation/translation ambiguity of near-planar views;
    - else, if a pure rotation explains the matches, only the rotation is taken and the centre holds,
      so a static camera or a pan does not drift. "Explains" means a median misfit below
      ``keyframe_parallax_px`` with ``scale="relative"``, where the two-view pose seeds the depths of
      all later PnP steps and must not come from a baseline too short to fix the translation, and
      below ``min_parallax_px`` with ``scale="unit"``, where each step stands alone;
    - else the essential matrix (5-point RANSAC, cheirality) gives the motion, at the length of the
      last step (``scale="relative"``) or unit length (``scale="unit"``, the paper's choice).

    A frame becomes the keyframe once its parallax reaches ``keyframe_parallax_px`` or its matches
    drop below ``rekey_fraction`` of the keyframe's; its pose is then polished on the Sampson error
    and its points triangulated.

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
        "keyframe_parallax_px": 4.0,
        "rekey_fraction": 0.5,
        "ransac_threshold_px": 0.5,
        "ransac_batch": 16,
        "ransac_rounds": 8,
        "rotation_hypotheses": 32,
        "refine_iterations": 5,
        "min_triangulation_deg": 0.5,
        "min_pnp_points": 20,
        "pnp_iterations": 8,
        "pnp_threshold_px": 1.5,
        "pnp_min_inlier_ratio": 0.5,
        "pnp_confident_ratio": 0.9,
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
        self._step_length = 1.0  # length of the last two-view step, for the next one without depths
        # the last pose against the keyframe, the next PnP's start; None: no motion yet
        self._relative: Optional[tuple[torch.Tensor, torch.Tensor]] = None
        self._held = 0

    def _bearings(self, points: torch.Tensor) -> torch.Tensor:
        rays = torch.cat([points.double(), torch.ones_like(points[:, :1], dtype=torch.float64)], 1) @ self._k_inv.T
        return rays / rays.norm(dim=1, keepdim=True)

    def _new_keyframe(self, keypoints, descriptors, depths: Optional[torch.Tensor] = None) -> None:
        if depths is None:
            depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        self._keyframe = _Keyframe(keypoints, descriptors, self._rotation, self._center, depths)
        self._relative = None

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
        kf.matches = kf.matches or pairs.shape[0]
        b1, b2 = self._bearings(kf.keypoints[pairs[:, 0]]), self._bearings(keypoints[pairs[:, 1]])
        rotation, residual = rotation_ransac(
            b1, b2, self._focal, c["ransac_threshold_px"], c["rotation_hypotheses"], self._generator
        )
        parallax = float(residual.median())
        rekey = parallax >= c["keyframe_parallax_px"] or pairs.shape[0] < c["rekey_fraction"] * kf.matches
        known = kf.depths[pairs[:, 0]]
        if c["scale"] == "relative" and int(torch.isfinite(known).sum()) >= c["min_pnp_points"]:
            tracked = self._pnp_step(pairs, b1, b2, known, rekey, keypoints, descriptors)
            if tracked is not None:
                return tracked
        if parallax < c["keyframe_parallax_px" if c["scale"] == "relative" else "min_parallax_px"]:
            return self._rotation_step(rotation, rekey, keypoints, descriptors)
        return self._essential_step(pairs, b1, b2, keypoints, descriptors)

    def _set_pose(self, rotation: torch.Tensor, translation: torch.Tensor) -> None:
        """Pose from the motion relative to the keyframe, ``X_new = R X_kf + t``."""
        kf = self._keyframe
        # back onto SO(3): over thousands of chained steps, rounding would drift the product off it
        self._rotation = nearest_rotation(kf.rotation @ rotation.T)
        self._center = kf.center - self._rotation @ translation

    def _rotation_step(self, rotation, rekey, keypoints, descriptors):
        self._set_pose(rotation, torch.zeros(3, dtype=torch.float64))
        if rekey:
            # the view is leaving the keyframe (a pan): move the keyframe, depths are lost
            self._new_keyframe(keypoints, descriptors)
        return self._result(StepStatus.ROTATION)

    def _rekey(self, rotation, translation, pairs, b1, b2, n1, n2, keypoints, descriptors):
        """Make the current frame the keyframe, with depths triangulated against the old one and carried over."""
        c = self.conf
        length = translation.norm()
        # the two-view polish of the whole pose, free of the old depths' noise
        rotation, direction = refine_pose(rotation, translation / length, n1, n2, c["refine_iterations"])
        translation = direction * length
        self._set_pose(rotation, translation)
        _, z2 = triangulate_depths(b1, b2, rotation, translation, c["min_triangulation_deg"])
        # a point of known depth that the new pose still explains carries it over (moved into the new
        # camera), averaged with its new triangulation: replacing it would restart the scale's noise at
        # every new keyframe (benchmarks/NOTES.md, entry 18)
        known = self._keyframe.depths[pairs[:, 0]]
        moved = (b1 * (known / b1[:, 2])[:, None]) @ rotation.T + translation
        misfit = (moved[:, :2] / moved[:, 2:] - n2).norm(dim=1) * self._focal
        carried = torch.isfinite(known) & (moved[:, 2] > 0) & (misfit < c["pnp_threshold_px"])
        fused = torch.where(torch.isfinite(z2), (moved[:, 2] + z2) / 2, moved[:, 2])
        z2 = torch.where(carried, fused, z2)
        depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        depths[pairs[:, 1]] = z2
        self._new_keyframe(keypoints, descriptors, depths)
        return self._result(StepStatus.TRACKED)

    def _pnp_step(self, pairs, b1, b2, known, rekey, keypoints, descriptors):
        """Pose from the keyframe's points of known depth; None when they do not explain the view."""
        c = self.conf
        have = torch.isfinite(known)
        points = b1[have] * (known[have] / b1[have, 2])[:, None]
        n2 = b2[:, :2] / b2[:, 2:]
        best = None
        # the last pose against this keyframe is the natural start; no motion is the fallback when
        # that start explains too few points (it can sit in the wrong basin of a near-planar view)
        no_motion = (torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
        for start_r, start_t in [no_motion] if self._relative is None else [self._relative, no_motion]:
            r, t, error = refine_pnp(start_r, start_t, points, n2[have], c["pnp_iterations"])
            inliers = int((error * self._focal < c["pnp_threshold_px"]).sum())
            if torch.isfinite(t).all() and (best is None or inliers > best[2]):
                best = (r, t, inliers)
            if best is not None and best[2] >= c["pnp_confident_ratio"] * int(have.sum()):
                break
        if best is None or best[2] < max(c["min_pnp_points"], c["pnp_min_inlier_ratio"] * int(have.sum())):
            return None
        rotation, translation = best[0], best[1]
        self._relative = (rotation, translation)
        if not rekey:
            self._set_pose(rotation, translation)
            return self._result(StepStatus.TRACKED)
        n1 = b1[:, :2] / b1[:, 2:]
        threshold = c["ransac_threshold_px"] / self._focal
        fit = sampson_inliers(rotation, translation, n1, n2, threshold)
        if int(fit.sum()) < c["min_inliers"] or translation.norm() == 0:
            self._set_pose(rotation, translation)
            return self._result(StepStatus.TRACKED)
        return self._rekey(rotation, translation, pairs[fit], b1[fit], b2[fit], n1[fit], n2[fit], keypoints, descriptors)

    def _essential_step(self, pairs, b1, b2, keypoints, descriptors):
        """Two-view pose when the keyframe has no known depths (start, after a pan or a cut)."""
        c, kf = self.conf, self._keyframe
        n1, n2 = b1[:, :2] / b1[:, 2:], b2[:, :2] / b2[:, 2:]
        fit = essential_ransac(
            n1, n2, c["ransac_threshold_px"] / self._focal, self._generator, c["ransac_batch"], c["ransac_rounds"]
        )
        if fit is None or int(fit.inliers.sum()) < c["min_inliers"]:
            return self._hold(keypoints, descriptors)
        inliers = fit.inliers
        x1, x2 = kf.keypoints[pairs[inliers, 0]], keypoints[pairs[inliers, 1]]
        rotation, direction, in_front = pose_from_essential(fit.matrix, self.intrinsics, x1, x2)
        if in_front < c["min_inliers"] // 2 or not (torch.isfinite(rotation).all() and torch.isfinite(direction).all()):
            return self._hold(keypoints, descriptors)
        length = 1.0 if c["scale"] == "unit" else self._step_length
        return self._rekey(
            rotation, direction * length, pairs[inliers], b1[inliers], b2[inliers], n1[inliers], n2[inliers],
            keypoints, descriptors,
        )
