"""Monocular visual odometry on Kornia: keyframe tracking, parallax gate, essential RANSAC, chained poses."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Any, Optional

import torch
import torch.nn.functional as F

from .cpu import matcher_dtype
from .epipolar import essential_ransac, nearest_rotation, pose_from_essential, rotation_ransac, triangulate_depths
from .pose_refinement import refine_pnp, refine_pose, sampson_inliers, sampson_score

__all__ = ["StepStatus", "match_features", "Odometry", "SCALES"]

SCALES = ("relative", "unit")


class StepStatus(enum.IntEnum):
    """How the pose of a sampled frame was obtained."""

    TRACKED = 0  # full pose: essential matrix, or the keyframe's 3D points (PnP), against the keyframe
    ROTATION = 1  # too little parallax against the keyframe: rotation only, the centre holds
    HELD = 2  # too few matches or inliers (blank frame, cut, blur): the whole pose holds
    FIRST = 3  # the first frame defines the world


def match_features(desc1: torch.Tensor, desc2: torch.Tensor, ratio: float, max_hamming: float,
                   dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Mutual nearest neighbours passing Lowe's ratio test both ways and a Hamming bound.

    The matches of Kornia's ``match_smnn`` (tested against it), computed from one matrix product: for
    +-1 descriptors the dot products are even integers of at most D = 256 in size, exact in bfloat16 and
    float32 alike, and ``|a - b|^2 = 2 D - 2 a.b``. Kornia's matcher sorts full distance rows with
    ``topk`` and costs ~15 ms for 700 x 700 descriptors; max passes over the product in int16, with the
    best entries masked in place for the second best, cost ~1.5 ms where bfloat16 is native and ~1.9 in
    float32 (:func:`seetrek_torch.cpu.matcher_dtype` picks per CPU).

    Args:
        desc1: (N1, D) +-1 descriptors; desc2: (N2, D).
        ratio: maximum ratio of the nearest to the second-nearest L2 distance, in both directions.
        max_hamming: maximum Hamming distance as a fraction of D.
        dtype: dtype of the product; None: this CPU's choice. The matches do not depend on it.

    Returns:
        (P, 2) long index pairs into desc1 and desc2.
    """
    if desc1.shape[0] < 2 or desc2.shape[0] < 2:
        return torch.zeros(0, 2, dtype=torch.long)
    dim = desc1.shape[1]
    dtype = dtype or matcher_dtype()
    # oneDNN compiles and caches a bfloat16 kernel per matrix shape (~1 MB each, 1 GB over a video whose
    # keypoint counts vary); padding to a multiple of 128 rows keeps the shapes few, and padding rows
    # do not change the other entries of the product
    n1, n2 = desc1.shape[0], desc2.shape[0]
    size = -(-max(n1, n2) // 128) * 128
    padded1 = F.pad(desc1.to(dtype), (0, 0, 0, size - n1))
    padded2 = F.pad(desc2.to(dtype), (0, 0, 0, size - n2))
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


Pose = tuple[torch.Tensor, torch.Tensor, StepStatus]  # rotation (3, 3), centre (3,), status


@dataclass
class _Track:
    """One reading of the camera's motion: its keyframe and pose, and its poses not yet settled."""

    rotation: torch.Tensor  # (3, 3) camera-to-world
    center: torch.Tensor  # (3,)
    keyframe: Optional[_Keyframe] = None
    # the last pose against the keyframe, the next PnP's start; None: no motion yet
    relative: Optional[tuple[torch.Tensor, torch.Tensor]] = None
    held: int = 0
    support: float = 0.0  # epipolar MSAC of its PnP poses on all matches since the tracks split
    explained: bool = False  # its points of known depth gave the pose of the last frame
    poses: list[Pose] = field(default_factory=list)

    def fork(self) -> "_Track":
        return replace(self, poses=list(self.poses))


@dataclass
class _Matched:
    """A frame matched against a keyframe: index pairs (P, 2), unit bearings (P, 3) in both, the best
    pure rotation (3, 3), the median misfit of that rotation in pixels (the parallax) and how many
    matches it fits within ``ransac_threshold_px`` (the still part of the view)."""

    pairs: torch.Tensor
    b1: torch.Tensor
    b2: torch.Tensor
    rotation: torch.Tensor
    parallax: float
    still: int


class Odometry:
    """Chains the poses of a stream of frames into camera-to-world poses.

    The world is the first frame's camera (x right, y down, z forward). Each frame is matched against
    the current keyframe:

    - if the keyframe has points of known depth, the pose comes from them (robust Gauss-Newton PnP,
      started from the last pose and from no motion, the better kept); they fix the scale and
      resolve the rotation/translation ambiguity of near-planar views;
    - a view that moved by more than the keyframe parallax, but of which a pure rotation still fits at
      least ``still_share`` of the matches within ``ransac_threshold_px`` (and ``min_inliers`` of them), is
      a still camera with something moving in front of it (a hand with an object): only the rotation is
      taken, and the keyframe with its depths stays unless the matches to it ran low. Otherwise the
      moving part's matches would make a translation, and the depths triangulated from it would carry
      that translation on. On real clips such views had 25-35% of their matches that close; on rendered
      hand-held walks, whose distant points fit a rotation best, at most 15% (``bench_odometry.py
      --real``, ``benchmarks/NOTES.md`` entry 38);
    - else, if a pure rotation explains the matches, only the rotation is taken and the centre holds,
      so a static camera or a pan does not drift. "Explains" means a median misfit below
      ``keyframe_parallax_px`` with ``scale="relative"``, where the two-view pose seeds the depths of
      all later PnP steps and must not come from a baseline too short to fix the translation, and
      below ``min_parallax_px`` with ``scale="unit"``, where each step stands alone;
    - else the essential matrix (5-point RANSAC, cheirality) gives the motion at unit length; with
      ``scale="relative"`` the depths it triangulates carry that scale on through the PnP steps, with
      ``scale="unit"`` (the paper's choice) every step has it.

    A frame becomes the keyframe once its parallax reaches ``keyframe_parallax_px`` or its matches
    drop below ``rekey_fraction`` of the keyframe's; its pose is then polished on the Sampson error
    and its points triangulated.

    Near-planar views: when a two-view step's best rival motion (another translation axis) scores
    within ``rival_ratio`` of the winner and still differs from it after the polish, both are followed
    (``scale="relative"``) as two tracks, each with its own depths. The evidence is the epipolar MSAC
    of each track's PnP poses on all the matches (the same points for both). A track is dropped once it
    trails by ``split_margin`` after ``split_min_frames``, when its depths fail to explain a frame that
    the other's explain, or after ``split_frames``. Meanwhile :meth:`update` returns the pose of the
    track ahead, and :meth:`trajectory` gives the kept track's poses for those frames.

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
        "still_share": 0.2,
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
        "rival_ratio": 0.9,
        "rival_angle_deg": 30.0,
        "split_frames": 12,
        "split_min_frames": 3,
        "split_margin": 0.05,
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
        self._tracks = [_Track(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))]
        self._forks: list[_Track] = []  # tracks split off during the current frame
        self._split_age = 0  # frames since the tracks split
        self._settled: list[Pose] = []

    def update(self, keypoints: torch.Tensor, descriptors: torch.Tensor) -> Pose:
        matched: dict[int, Optional[_Matched]] = {}
        for track in self._tracks:
            self._step(track, keypoints, descriptors, matched)
        if self._forks:
            self._tracks += self._forks
            self._forks, self._split_age = [], 0
            for track in self._tracks:
                track.support = 0.0
        rotation, center, status = self._leader().poses[-1]
        self._settle()
        return rotation.clone(), center.clone(), status

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every frame's pose so far: rotations (M, 3, 3), centres (M, 3) float64, status (M,) int8.

        While two readings of a near-planar start are followed, their frames have the leading one's poses.
        """
        poses = self._settled + self._leader().poses
        if not poses:
            empty = torch.zeros(0, dtype=torch.float64)
            return empty.reshape(0, 3, 3), empty.reshape(0, 3), torch.zeros(0, dtype=torch.int8)
        rotations, centers, status = zip(*poses)
        return torch.stack(rotations), torch.stack(centers), torch.tensor([int(s) for s in status], dtype=torch.int8)

    def _leader(self) -> _Track:
        """The track of most support since the split (the first on ties: the two-view winner)."""
        return max(self._tracks, key=lambda track: track.support)

    def _settle(self) -> None:
        """Decide between split tracks once the evidence is in; move a lone track's poses to the settled ones.

        A track whose own depths fail to explain a frame that another track's explain is dropped; when
        all fail, each restarts from a two-view pose and there is nothing left to compare: the leader stays.
        """
        c = self.conf
        if len(self._tracks) > 1:
            self._split_age += 1
            if self._split_age > 1:  # after the frame of the split itself, every track has depths
                explained = [track for track in self._tracks if track.explained]
                if len(explained) < len(self._tracks):
                    self._tracks = explained or [self._leader()]
        if len(self._tracks) > 1:
            leader = self._leader()
            behind = all(t.support < (1 - c["split_margin"]) * leader.support for t in self._tracks if t is not leader)
            if self._split_age >= c["split_frames"] or (behind and self._split_age >= c["split_min_frames"]):
                self._tracks = [leader]
        if len(self._tracks) == 1:
            self._settled += self._tracks[0].poses
            self._tracks[0].poses.clear()

    def _bearings(self, points: torch.Tensor) -> torch.Tensor:
        rays = torch.cat([points.double(), torch.ones_like(points[:, :1], dtype=torch.float64)], 1) @ self._k_inv.T
        return rays / rays.norm(dim=1, keepdim=True)

    def _match(self, kf: _Keyframe, keypoints: torch.Tensor, descriptors: torch.Tensor) -> Optional[_Matched]:
        c = self.conf
        pairs = match_features(kf.descriptors, descriptors, c["ratio"], c["max_hamming"])
        if pairs.shape[0] < c["min_matches"]:
            return None
        b1, b2 = self._bearings(kf.keypoints[pairs[:, 0]]), self._bearings(keypoints[pairs[:, 1]])
        rotation, residual = rotation_ransac(
            b1, b2, self._focal, c["ransac_threshold_px"], c["rotation_hypotheses"], self._generator
        )
        still = int((residual < c["ransac_threshold_px"]).sum())
        return _Matched(pairs, b1, b2, rotation, float(residual.median()), still)

    def _new_keyframe(self, track: _Track, keypoints, descriptors, depths: Optional[torch.Tensor] = None) -> None:
        if depths is None:
            depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        track.keyframe = _Keyframe(keypoints, descriptors, track.rotation, track.center, depths)
        track.relative = None

    def _result(self, track: _Track, status: StepStatus) -> None:
        track.poses.append((track.rotation, track.center, status))

    def _hold(self, track: _Track, keypoints, descriptors) -> None:
        track.held += 1
        if track.held > self.conf["max_held"]:
            # a cut to a new scene: start over from here, the pose continues where it was
            self._new_keyframe(track, keypoints, descriptors)
            track.held = 0
        self._result(track, StepStatus.HELD)

    def _step(self, track: _Track, keypoints, descriptors, matched: dict[int, Optional[_Matched]]) -> None:
        """Move ``track`` to the frame; matches against a keyframe that tracks share are made once."""
        c = self.conf
        kf, track.explained = track.keyframe, False
        if kf is None:
            self._new_keyframe(track, keypoints, descriptors)
            return self._result(track, StepStatus.FIRST)
        # split tracks that rekeyed on the same frame hold keyframes of the same features
        if id(kf.descriptors) not in matched:
            matched[id(kf.descriptors)] = self._match(kf, keypoints, descriptors)
        m = matched[id(kf.descriptors)]
        if m is None:
            return self._hold(track, keypoints, descriptors)
        track.held = 0
        kf.matches = kf.matches or m.pairs.shape[0]
        thinned = m.pairs.shape[0] < c["rekey_fraction"] * kf.matches
        moved = m.parallax >= c["keyframe_parallax_px"]
        if moved and m.still >= max(c["min_inliers"], c["still_share"] * m.pairs.shape[0]):
            return self._rotation_step(track, m.rotation, thinned, keypoints, descriptors)
        rekey = moved or thinned
        known = kf.depths[m.pairs[:, 0]]
        if c["scale"] == "relative" and int(torch.isfinite(known).sum()) >= c["min_pnp_points"]:
            if self._pnp_step(track, m, known, rekey, keypoints, descriptors):
                return
        if m.parallax < c["keyframe_parallax_px" if c["scale"] == "relative" else "min_parallax_px"]:
            return self._rotation_step(track, m.rotation, rekey, keypoints, descriptors)
        self._essential_step(track, m, keypoints, descriptors)

    def _set_pose(self, track: _Track, rotation: torch.Tensor, translation: torch.Tensor) -> None:
        """Pose from the motion relative to the keyframe, ``X_new = R X_kf + t``."""
        kf = track.keyframe
        # back onto SO(3): over thousands of chained steps, rounding would drift the product off it
        track.rotation = nearest_rotation(kf.rotation @ rotation.T)
        track.center = kf.center - track.rotation @ translation

    def _rotation_step(self, track, rotation, rekey, keypoints, descriptors) -> None:
        self._set_pose(track, rotation, torch.zeros(3, dtype=torch.float64))
        if rekey:
            # the view is leaving the keyframe (a pan): move the keyframe, depths are lost
            self._new_keyframe(track, keypoints, descriptors)
        self._result(track, StepStatus.ROTATION)

    def _rekey(self, track, rotation, translation, pairs, b1, b2, n1, n2, keypoints, descriptors) -> None:
        """Make the current frame the keyframe, with depths triangulated against the old one and carried over."""
        c = self.conf
        length = translation.norm()
        # the two-view polish of the whole pose, free of the old depths' noise
        rotation, direction = refine_pose(rotation, translation / length, n1, n2, c["refine_iterations"])
        translation = direction * length
        self._set_pose(track, rotation, translation)
        _, z2 = triangulate_depths(b1, b2, rotation, translation, c["min_triangulation_deg"])
        # a point of known depth that the new pose still explains carries it over (moved into the new
        # camera), averaged with its new triangulation: replacing it would restart the scale's noise at
        # every new keyframe (benchmarks/NOTES.md, entry 18)
        known = track.keyframe.depths[pairs[:, 0]]
        moved = (b1 * (known / b1[:, 2])[:, None]) @ rotation.T + translation
        misfit = (moved[:, :2] / moved[:, 2:] - n2).norm(dim=1) * self._focal
        carried = torch.isfinite(known) & (moved[:, 2] > 0) & (misfit < c["pnp_threshold_px"])
        fused = torch.where(torch.isfinite(z2), (moved[:, 2] + z2) / 2, moved[:, 2])
        z2 = torch.where(carried, fused, z2)
        depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        depths[pairs[:, 1]] = z2
        self._new_keyframe(track, keypoints, descriptors, depths)
        self._result(track, StepStatus.TRACKED)

    def _pnp_step(self, track: _Track, m: _Matched, known, rekey, keypoints, descriptors) -> bool:
        """Pose from the keyframe's points of known depth; False when they do not explain the view."""
        c = self.conf
        have = torch.isfinite(known)
        points = m.b1[have] * (known[have] / m.b1[have, 2])[:, None]
        n2 = m.b2[:, :2] / m.b2[:, 2:]
        best = None
        # the last pose against this keyframe is the natural start; no motion is the fallback when
        # that start explains too few points (it can sit in the wrong basin of a near-planar view)
        no_motion = (torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
        for start_r, start_t in [no_motion] if track.relative is None else [track.relative, no_motion]:
            r, t, error = refine_pnp(start_r, start_t, points, n2[have], c["pnp_iterations"])
            inliers = int((error * self._focal < c["pnp_threshold_px"]).sum())
            if torch.isfinite(t).all() and (best is None or inliers > best[2]):
                best = (r, t, inliers)
            if best is not None and best[2] >= c["pnp_confident_ratio"] * int(have.sum()):
                break
        if best is None or best[2] < max(c["min_pnp_points"], c["pnp_min_inlier_ratio"] * int(have.sum())):
            return False
        rotation, translation = best[0], best[1]
        track.relative, track.explained = (rotation, translation), True
        n1 = m.b1[:, :2] / m.b1[:, 2:]
        threshold = c["ransac_threshold_px"] / self._focal
        if len(self._tracks) > 1:
            # the evidence between split tracks: the epipolar fit of the pose on all the matches, the same
            # points for every track (its own points of known depth would favour the track with more)
            track.support += sampson_score(rotation, translation, n1, n2, threshold)
        if not rekey:
            self._set_pose(track, rotation, translation)
            self._result(track, StepStatus.TRACKED)
            return True
        fit = sampson_inliers(rotation, translation, n1, n2, threshold)
        if int(fit.sum()) < c["min_inliers"] or translation.norm() == 0:
            self._set_pose(track, rotation, translation)
            self._result(track, StepStatus.TRACKED)
            return True
        self._rekey(track, rotation, translation, m.pairs[fit], m.b1[fit], m.b2[fit], n1[fit], n2[fit],
                    keypoints, descriptors)
        return True

    def _essential_step(self, track: _Track, m: _Matched, keypoints, descriptors) -> None:
        """Two-view pose when the keyframe has no known depths (start, after a pan or a cut).

        A rival motion of nearly the winner's score is followed as a track of its own (class docstring).
        """
        c = self.conf
        n1, n2 = m.b1[:, :2] / m.b1[:, 2:], m.b2[:, :2] / m.b2[:, 2:]
        # only a lone track with depths to compare can split: otherwise no rival is looked for
        splits = c["scale"] == "relative" and len(self._tracks) == 1 and not self._forks
        fit, rival = essential_ransac(
            n1, n2, c["ransac_threshold_px"] / self._focal, self._generator, c["ransac_batch"], c["ransac_rounds"],
            rival_angle_deg=c["rival_angle_deg"] if splits else None,
        )
        # the rival's track starts from this one as it is before the winner moves it
        forked = track.fork() if rival is not None and rival.score >= c["rival_ratio"] * fit.score else None
        start = track.center
        if not self._two_view(track, fit, m, n1, n2, keypoints, descriptors):
            return self._hold(track, keypoints, descriptors)
        # the polish can carry the rival into the winner's motion: then it is no other reading
        if forked is not None and self._two_view(forked, rival, m, n1, n2, keypoints, descriptors):
            cosine = F.cosine_similarity(track.center - start, forked.center - start, dim=0)
            if float(cosine) < math.cos(math.radians(c["rival_angle_deg"])):
                self._forks.append(forked)

    def _two_view(self, track: _Track, fit, m: _Matched, n1, n2, keypoints, descriptors) -> bool:
        """Rekey ``track`` on an essential fit; False when the fit is too weak or puts the points behind."""
        c = self.conf
        if fit is None or int(fit.inliers.sum()) < c["min_inliers"]:
            return False
        inliers = fit.inliers
        x1, x2 = track.keyframe.keypoints[m.pairs[inliers, 0]], keypoints[m.pairs[inliers, 1]]
        rotation, direction, in_front = pose_from_essential(fit.matrix, self.intrinsics, x1, x2)
        if in_front < c["min_inliers"] // 2 or not (torch.isfinite(rotation).all() and torch.isfinite(direction).all()):
            return False
        # unit length, with either scale: carrying the last step's length over to a restart after a pan or
        # a lost track was tried and made the fast walk's ATE/spread worse (0.40 -> 0.61, NOTES.md entry 36)
        self._rekey(
            track, rotation, direction, m.pairs[inliers], m.b1[inliers], m.b2[inliers], n1[inliers],
            n2[inliers], keypoints, descriptors,
        )
        return True
