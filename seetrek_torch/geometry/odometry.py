"""Monocular visual odometry on Kornia: chained camera poses, and the two readings a near-planar start can have."""

from __future__ import annotations

from typing import Any, Optional

import torch

from .keyframe_tracking import KeyframeTracker, Matched, Pose, StepStatus, Track

__all__ = ["StepStatus", "Odometry", "SCALES"]

SCALES = ("relative", "unit")


class Odometry:
    """Chains the poses of a stream of frames into camera-to-world poses.

    The world is the first frame's camera (x right, y down, z forward). Each track of frames
    moves against its keyframe with a :class:`~.keyframe_tracking.KeyframeTracker`.

    Near-planar views: when a two-view step's best rival motion (another translation axis) scores
    within ``rival_ratio`` of the winner and still differs from it after the polish, both are followed
    (``scale="relative"``) as two tracks, each with its own depths. The evidence is the epipolar MSAC
    of each track's PnP poses on all the matches (the same points for both). A track is dropped once it
    trails by ``split_margin`` after ``split_min_frames``, when its depths fail to explain a frame that
    the other's explain, or after ``split_frames``. Meanwhile :meth:`update` returns the pose of the
    track ahead, and :meth:`trajectory` gives the kept track's poses for those frames.

    A start from a keyframe whose depths give no pose (the first frame, after a pan or a cut;
    ``scale="relative"``): its frames keep the keyframe's centre (rotation-only steps) until the parallax
    reaches ``keyframe_parallax_px`` and a two-view step fixes the translation. Those whose parallax had
    passed ``min_parallax_px`` were moving, so :meth:`trajectory` places them along that step by their
    parallax over the step's; :meth:`update` returned them where they were held.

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
        "unmoved_share": 0.1,
        "unmoved_spread": 0.2,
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
        "keep_points": False,
    }

    def __init__(self, intrinsics: torch.Tensor, **conf: Any) -> None:
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Odometry: unknown option(s) {sorted(unknown)}")
        self.conf = {**self.default_conf, **conf}
        if self.conf["scale"] not in SCALES:
            raise ValueError(f"Odometry: scale must be one of {SCALES}, got {self.conf['scale']!r}")
        self._tracker = KeyframeTracker(intrinsics, self.conf)
        self._tracks = [Track(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))]
        self._forks: list[Track] = []  # tracks split off during the current frame
        self._split_age = 0  # frames since the tracks split
        self._settled: list[Pose] = []

    def update(self, keypoints: torch.Tensor, descriptors: torch.Tensor) -> Pose:
        """The pose of the next frame, from its ``keypoints (N, 2)`` in pixels and ``descriptors (N, D)``."""
        matched: dict[int, Optional[Matched]] = {}
        compare = len(self._tracks) > 1
        for track in self._tracks:
            fork = self._tracker.step(track, keypoints, descriptors, matched, compare)
            if fork is not None:
                self._forks.append(fork)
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

        While two readings of a near-planar start are followed, their frames have the leading one's poses;
        moving frames held at a depthless keyframe's centre stay there until a two-view step places them
        (class docstring).
        """
        poses = self._settled + self._leader().poses
        if not poses:
            empty = torch.zeros(0, dtype=torch.float64)
            return empty.reshape(0, 3, 3), empty.reshape(0, 3), torch.zeros(0, dtype=torch.int8)
        rotations, centers, status = zip(*poses)
        return torch.stack(rotations), torch.stack(centers), torch.tensor([int(s) for s in status], dtype=torch.int8)

    def points(self) -> list[tuple[int, torch.Tensor]]:
        """The triangulated points of the kept reading: ``(frame, (P, 3) float32 world points)`` per keyframe
        (none unless made with ``keep_points=True``).

        ``frame`` is the keyframe's place among the frames given to :meth:`update`; the points are in the
        frame and scale of :meth:`trajectory` (relative scale: they scale with the path).
        """
        return list(self._leader().points)

    def _leader(self) -> Track:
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
            # frames a two-view step may still place along itself stay with the track
            track = self._tracks[0]
            done = len(track.poses) - len(track.pending)
            self._settled += track.poses[:done]
            del track.poses[:done]
