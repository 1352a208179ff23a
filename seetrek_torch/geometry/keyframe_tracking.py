"""Keyframe tracking: one reading of the camera's motion, moved from frame to frame against its keyframe.

The kinds of step (PnP on the keyframe's points of known depth, rotation only, essential matrix, hold),
rekeying with triangulated depths, and the rival reading a near-planar two-view step forks off.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Any, Optional

import torch
import torch.nn.functional as F

from .epipolar import (
    essential_ransac, nearest_rotation, pose_from_essential, rotation_ransac, rotation_residual_px, triangulate_depths,
)
from .matching import match_features
from .pose_refinement import refine_pnp, refine_pose, sampson_inliers, sampson_score

__all__ = ["StepStatus", "Pose", "Keyframe", "Track", "Matched", "KeyframeTracker"]


class StepStatus(enum.IntEnum):
    """How the pose of a sampled frame was obtained."""

    TRACKED = 0  # full pose: essential matrix, or the keyframe's 3D points (PnP), against the keyframe
    ROTATION = 1  # too little parallax against the keyframe: rotation only, the centre holds
    HELD = 2  # too few matches or inliers (blank frame, cut, blur): the whole pose holds
    FIRST = 3  # the first frame defines the world


@dataclass
class Keyframe:
    keypoints: torch.Tensor  # (N, 2) pixels
    descriptors: torch.Tensor  # (N, D)
    rotation: torch.Tensor  # (3, 3) camera-to-world
    center: torch.Tensor  # (3,)
    depths: torch.Tensor  # (N,) depth of each keypoint in world units, NaN when unknown
    matches: int = 0  # matches of the first frame tracked against this keyframe


Pose = tuple[torch.Tensor, torch.Tensor, StepStatus]  # rotation (3, 3), centre (3,), status


@dataclass
class Track:
    """One reading of the camera's motion: its keyframe and pose, and its poses not yet settled."""

    rotation: torch.Tensor  # (3, 3) camera-to-world
    center: torch.Tensor  # (3,)
    keyframe: Optional[Keyframe] = None
    # the last pose against the keyframe, the next PnP's start; None: no motion yet
    relative: Optional[tuple[torch.Tensor, torch.Tensor]] = None
    held: int = 0
    support: float = 0.0  # epipolar MSAC of its PnP poses on all matches since the tracks split
    explained: bool = False  # its points of known depth gave the pose of the last frame
    poses: list[Pose] = field(default_factory=list)
    # the parallax of each of its last poses held at the keyframe's centre by plain rotation-only steps
    # though past min_parallax_px: the frames a two-view step from that keyframe places along itself
    # (KeyframeTracker); not yet settled
    pending: list[float] = field(default_factory=list)
    frames: int = 0  # frames this reading has moved through
    # (frame, (P, 3) float32 world points) of each keyframe with triangulated depths, as it was made
    points: list[tuple[int, torch.Tensor]] = field(default_factory=list)

    def fork(self) -> "Track":
        return replace(self, poses=list(self.poses), points=list(self.points), pending=list(self.pending))


@dataclass
class Matched:
    """A frame matched against a keyframe: index pairs (P, 2), unit bearings (P, 3) in both, the best
    pure rotation (3, 3), the median misfit of that rotation in pixels (the parallax) and how many
    matches it fits within ``ransac_threshold_px`` (the still part of the view)."""

    pairs: torch.Tensor
    b1: torch.Tensor
    b2: torch.Tensor
    rotation: torch.Tensor
    parallax: float
    still: int


_NO_ROTATION = torch.eye(3, dtype=torch.float64)


def _spread(points: torch.Tensor, chosen: torch.Tensor, grid: int = 8) -> float:
    """Of the cells of a ``grid`` x ``grid`` partition of the extent of ``points (P, 2)`` that hold any of
    them, the share that hold a ``chosen (P,)`` one."""
    points = points.double()
    low = points.min(0).values
    span = (points.max(0).values - low).clamp_min(1e-9)
    cells = ((points - low) / span * grid).long().clamp(max=grid - 1)
    ids = cells[:, 0] * grid + cells[:, 1]
    return ids[chosen].unique().numel() / ids.unique().numel()


class KeyframeTracker:
    """Moves a :class:`Track` from frame to frame against its keyframe.

    Each frame is matched against the track's keyframe, and the rules below are tried in this order:

    - a view that moved by more than the keyframe parallax, of which no motion at all fits at least
      ``unmoved_share`` of the matches within ``ransac_threshold_px`` (and ``min_inliers`` of them), spread
      over at least ``unmoved_spread`` of the occupied cells of an 8x8 grid over the matches' extent, is a
      still camera behind a large moving object: the pose returns to the keyframe's, and the keyframe with
      its depths stays unless the matches to it ran low. The sampled rotations can all follow the object
      and miss the background, and a sixth of the matches can be all the background has. On real clips
      of a still camera such views had 17-38% of their matches unmoved, spread over 26-54% of the cells;
      on rendered walks at most 2.4% and 5%, and a caption burned into a corner about 4% of the cells
      (NOTES.md entry 40). A still region that spans the view (a vehicle's dashboard, a banner across the
      frame) would pass too;
    - a moved view of which a pure rotation still fits at least ``still_share`` of the matches (and
      ``min_inliers``) is a still camera turning with something moving in front of it (a hand with an
      object): only the rotation is taken, and the keyframe with its depths stays unless the matches to
      it ran low. Otherwise the moving part's matches would make a translation, and the depths
      triangulated from it would carry that translation on. On real clips such views had 25-35% of their
      matches that close; on rendered hand-held walks, whose distant points fit a rotation best, at most
      15% (``bench_odometry.py --real``, ``benchmarks/NOTES.md`` entry 38);
    - if the keyframe has points of known depth, the pose comes from them (robust Gauss-Newton PnP,
      started from the last pose and from no motion, the better kept); they fix the scale and
      resolve the rotation/translation ambiguity of near-planar views;
    - else, if a pure rotation explains the matches, only the rotation is taken and the centre holds,
      so a static camera or a pan does not drift. "Explains" means a median misfit below
      ``keyframe_parallax_px`` with ``scale="relative"``, where the two-view pose seeds the depths of
      all later PnP steps and must not come from a baseline too short to fix the translation, and
      below ``min_parallax_px`` with ``scale="unit"``, where each step stands alone;
    - else the essential matrix (5-point RANSAC, cheirality) gives the motion at unit length; with
      ``scale="relative"`` the depths it triangulates carry that scale on through the PnP steps, with
      ``scale="unit"`` (the paper's choice) every step has it. The frames just before it that the
      previous rule held at the keyframe's centre with a misfit of ``min_parallax_px`` or more (``Track.pending``,
      kept unsettled) were moving: their centres move along this step by their misfit over its own. A
      hold, a frame back under ``min_parallax_px``, another kind of step or a new keyframe ends such a run
      for good. With ``scale="unit"`` no frame is held past ``min_parallax_px``, so none is placed.

    A frame becomes the keyframe once its parallax reaches ``keyframe_parallax_px`` or its matches
    drop below ``rekey_fraction`` of the keyframe's; its pose is then polished on the Sampson error
    and its points triangulated.
    """

    def __init__(self, intrinsics: torch.Tensor, conf: dict[str, Any]) -> None:
        """``intrinsics``: (3, 3) of the frames; ``conf``: :attr:`Odometry.default_conf` with the caller's choices."""
        self.conf = conf
        self.intrinsics = intrinsics.double()
        self._k_inv = torch.linalg.inv(self.intrinsics)
        self._focal = float(self.intrinsics[0, 0])
        self._generator = torch.Generator().manual_seed(conf["seed"])

    def _bearings(self, points: torch.Tensor) -> torch.Tensor:
        rays = torch.cat([points.double(), torch.ones_like(points[:, :1], dtype=torch.float64)], 1) @ self._k_inv.T
        return rays / rays.norm(dim=1, keepdim=True)

    def _match(self, kf: Keyframe, keypoints: torch.Tensor, descriptors: torch.Tensor) -> Optional[Matched]:
        c = self.conf
        pairs = match_features(kf.descriptors, descriptors, c["ratio"], c["max_hamming"])
        if pairs.shape[0] < c["min_matches"]:
            return None
        b1, b2 = self._bearings(kf.keypoints[pairs[:, 0]]), self._bearings(keypoints[pairs[:, 1]])
        rotation, residual = rotation_ransac(
            b1, b2, self._focal, c["ransac_threshold_px"], c["rotation_hypotheses"], self._generator
        )
        still = int((residual < c["ransac_threshold_px"]).sum())
        return Matched(pairs, b1, b2, rotation, float(residual.median()), still)

    def _unmoved(self, kf: Keyframe, m: Matched) -> bool:
        """Whether no motion at all fits ``unmoved_share`` of the matches (and ``min_inliers``) within
        ``ransac_threshold_px``, spread over ``unmoved_spread`` of the occupied cells of an 8x8 grid over the
        matches' extent: the still background behind a moving object (class docstring)."""
        c = self.conf
        fits = rotation_residual_px(_NO_ROTATION, m.b1, m.b2, self._focal) < c["ransac_threshold_px"]
        if int(fits.sum()) < max(c["min_inliers"], c["unmoved_share"] * fits.numel()):
            return False
        return _spread(kf.keypoints[m.pairs[:, 0]], fits) >= c["unmoved_spread"]

    def _new_keyframe(self, track: Track, keypoints, descriptors, depths: Optional[torch.Tensor] = None) -> None:
        if depths is None:
            depths = torch.full((keypoints.shape[0],), float("nan"), dtype=torch.float64)
        elif self.conf["keep_points"]:
            self._keep_points(track, keypoints, depths)
        track.keyframe = Keyframe(keypoints, descriptors, track.rotation, track.center, depths)
        track.relative = None

    def _keep_points(self, track: Track, keypoints: torch.Tensor, depths: torch.Tensor) -> None:
        """Note the new keyframe's points of known depth in world coordinates, for lifting detections to 3D."""
        known = torch.isfinite(depths)
        if not bool(known.any()):
            return
        rays = self._bearings(keypoints[known])
        in_camera = rays * (depths[known] / rays[:, 2])[:, None]  # depths are z in the keyframe's camera
        track.points.append((track.frames, (in_camera @ track.rotation.T + track.center).float()))

    def _result(self, track: Track, status: StepStatus) -> None:
        track.poses.append((track.rotation, track.center, status))
        track.frames += 1

    def _hold(self, track: Track, keypoints, descriptors) -> None:
        track.held += 1
        if track.held > self.conf["max_held"]:
            # a cut to a new scene: start over from here, the pose continues where it was
            self._new_keyframe(track, keypoints, descriptors)
            track.held = 0
        self._result(track, StepStatus.HELD)

    def step(self, track: Track, keypoints: torch.Tensor, descriptors: torch.Tensor,
             matched: dict[int, Optional[Matched]], compare: bool) -> Optional[Track]:
        """Move ``track`` to the frame of ``keypoints (N, 2)`` and ``descriptors (N, D)``.

        Args:
            matched: matches against a keyframe, by its descriptors' id, shared by the tracks of one frame.
            compare: several tracks are being compared: add this frame's evidence to ``track.support``; else
                ``track`` is the lone track, and a two-view step may fork a rival reading of the motion.

        Returns:
            the rival track forked off by a near-planar two-view step, else None.
        """
        c = self.conf
        kf, track.explained = track.keyframe, False
        # the run of moving frames held at the centre goes on only through a plain rotation-only step
        # that keeps the keyframe (below); every other step ends it, and its frames stay where they are
        pending, track.pending = track.pending, []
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
        if moved and self._unmoved(kf, m):
            return self._rotation_step(track, _NO_ROTATION, thinned, keypoints, descriptors)
        if moved and m.still >= max(c["min_inliers"], c["still_share"] * m.pairs.shape[0]):
            return self._rotation_step(track, m.rotation, thinned, keypoints, descriptors)
        rekey = moved or thinned
        known = kf.depths[m.pairs[:, 0]]
        if c["scale"] == "relative" and int(torch.isfinite(known).sum()) >= c["min_pnp_points"]:
            if self._pnp_step(track, m, known, rekey, keypoints, descriptors, compare):
                return None
        if m.parallax < c["keyframe_parallax_px" if c["scale"] == "relative" else "min_parallax_px"]:
            self._rotation_step(track, m.rotation, rekey, keypoints, descriptors)
            if not rekey and m.parallax >= c["min_parallax_px"]:
                pending.append(m.parallax)
                track.pending = pending
            return None
        return self._essential_step(track, m, pending, keypoints, descriptors, may_split=not compare)

    def _set_pose(self, track: Track, rotation: torch.Tensor, translation: torch.Tensor) -> None:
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

    def _pnp_step(self, track: Track, m: Matched, known, rekey, keypoints, descriptors, compare: bool) -> bool:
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
        if compare:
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

    def _essential_step(self, track: Track, m: Matched, pending: list[float], keypoints, descriptors,
                        may_split: bool) -> Optional[Track]:
        """Two-view pose when the keyframe's depths give none (start, after a pan or a cut).

        A rival motion of nearly the winner's score is followed as a track of its own (class docstring).

        Args:
            pending: the parallax of each of the track's last frames held at the keyframe's centre while
                moving (``Track.pending``), placed along the step when it succeeds.
        """
        c = self.conf
        n1, n2 = m.b1[:, :2] / m.b1[:, 2:], m.b2[:, :2] / m.b2[:, 2:]
        # only a lone track with depths to compare can split: otherwise no rival is looked for
        splits = c["scale"] == "relative" and may_split
        fit, rival = essential_ransac(
            n1, n2, c["ransac_threshold_px"] / self._focal, self._generator, c["ransac_batch"], c["ransac_rounds"],
            rival_angle_deg=c["rival_angle_deg"] if splits else None,
        )
        # the rival's track starts from this one as it is before the winner moves it
        forked = track.fork() if rival is not None and rival.score >= c["rival_ratio"] * fit.score else None
        start = track.center
        if not self._two_view(track, fit, m, pending, n1, n2, keypoints, descriptors):
            return self._hold(track, keypoints, descriptors)
        # the polish can carry the rival into the winner's motion: then it is no other reading
        if forked is not None and self._two_view(forked, rival, m, pending, n1, n2, keypoints, descriptors):
            cosine = F.cosine_similarity(track.center - start, forked.center - start, dim=0)
            if float(cosine) < math.cos(math.radians(c["rival_angle_deg"])):
                return forked
        return None

    def _two_view(self, track: Track, fit, m: Matched, pending: list[float], n1, n2, keypoints, descriptors) -> bool:
        """Rekey ``track`` on an essential fit, and place its ``pending`` frames along the step; False when the
        fit is too weak or puts the points behind."""
        c = self.conf
        if fit is None or int(fit.inliers.sum()) < c["min_inliers"]:
            return False
        inliers = fit.inliers
        x1, x2 = track.keyframe.keypoints[m.pairs[inliers, 0]], keypoints[m.pairs[inliers, 1]]
        rotation, direction, in_front = pose_from_essential(fit.matrix, self.intrinsics, x1, x2)
        if in_front < c["min_inliers"] // 2 or not (torch.isfinite(rotation).all() and torch.isfinite(direction).all()):
            return False
        start = track.keyframe.center
        # unit length, with either scale: carrying the last step's length over to a restart after a pan or
        # a lost track was tried and made the fast walk's ATE/spread worse (0.40 -> 0.61, NOTES.md entry 36)
        self._rekey(
            track, rotation, direction, m.pairs[inliers], m.b1[inliers], m.b2[inliers], n1[inliers],
            n2[inliers], keypoints, descriptors,
        )
        self._place_along_step(track, start, pending, m.parallax)
        return True

    @staticmethod
    def _place_along_step(track: Track, start: torch.Tensor, pending: list[float], parallax: float) -> None:
        """Move the centres of the ``pending`` frames before the last from ``start`` (their keyframe's centre)
        along the last step, by their parallax over the step's ``parallax``: the parallax left after the
        best rotation grows with the baseline, and the frames that lacked enough of it to fix the
        translation did move (benchmarks/NOTES.md entry 43)."""
        step = track.center - start
        first = len(track.poses) - 1 - len(pending)
        for index, share in enumerate(p / parallax for p in pending):
            rotation, _, status = track.poses[first + index]
            track.poses[first + index] = (rotation, start + share * step, status)
