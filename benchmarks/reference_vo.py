"""The See&Trek authors' visual odometry, re-implemented for comparison (benchmark only, never the library).

Follows ``tools/multi-proc-video-skip.py`` of the authors' repository: OpenCV ORB (2000 features),
brute-force Hamming matching with cross-check, ``findEssentialMat(pts2, pts1, K, RANSAC, threshold=1)``
and ``recoverPose`` from every sampled frame to the last one that produced a pose, each step of unit
length, chained as ``cur_R = R_prev @ R``, ``cur_t = R_prev @ t + t_prev``. A frame with no descriptors,
fewer than 8 matches or no essential matrix is skipped (no pose; the next frame is matched against the
same previous frame), and any OpenCV exception drops the whole video, as their ``try/except`` does.

Because the points go in as ``(pts2, pts1)``, ``recoverPose`` returns the current camera's pose in the
previous camera's frame (``X_prev = R X_cur + t``), so the chain is camera-to-world with ``cur_t`` the
camera centre. The benchmark also scores the inverse reading and keeps the better one.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

__all__ = ["KITTI_INTRINSICS", "ReferenceTrack", "ReferenceOdometry", "reference_odometry"]

# The authors' tooling uses KITTI's camera matrix for every video.
KITTI_INTRINSICS = np.array([[718.8560, 0.0, 607.1928], [0.0, 718.8560, 185.2157], [0.0, 0.0, 1.0]])


@dataclass
class ReferenceTrack:
    """Output of :func:`reference_odometry`.

    Attributes:
        frame_indices: ``(M,)`` source frames that got a pose, the first one included.
        rotations: ``(M, 3, 3)`` their ``cur_R``.
        positions: ``(M, 3)`` their ``cur_t`` (what their plots show).
        sampled: sampled frames seen, the first one included.
        error: the exception when OpenCV (or anything else) threw and the video was dropped, else None.
        compute_s: seconds spent on odometry (grey conversion to pose), decoding excluded.
        features_s: of which ORB and matching (``detectAndCompute``, ``match``, the point lists).
        pose_s: of which ``findEssentialMat``, ``recoverPose`` and the chaining.
    """

    frame_indices: list[int] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    sampled: int = 0
    error: str | None = None
    compute_s: float = 0.0
    features_s: float = 0.0
    pose_s: float = 0.0


def _grey(frame: torch.Tensor) -> np.ndarray:
    """uint8 RGB ``(3, H, W)`` -> uint8 ``(H, W)``, as their ``cvtColor(BGR2GRAY)`` of a decoded frame."""
    return cv2.cvtColor(np.ascontiguousarray(frame.permute(1, 2, 0).numpy()), cv2.COLOR_RGB2GRAY)


class ReferenceOdometry:
    """The body of their loop, one sampled grey frame at a time; the poses accumulate in ``track``.

    Exceptions propagate: the caller decides, as their ``try/except`` around the whole video does.
    """

    def __init__(self, intrinsics: np.ndarray) -> None:
        self.track = ReferenceTrack()
        self.k = np.asarray(intrinsics, dtype=np.float64)
        self.orb = cv2.ORB_create(2000)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self.prev_kp = self.prev_des = None

    def update(self, index: int, grey: np.ndarray) -> bool:
        """Process sampled frame ``index`` (uint8 ``(H, W)``); True when it got a pose by a step.

        Their loop runs YOLO on exactly those frames (not on the first one, nor on a skipped one).
        """
        track = self.track
        track.sampled += 1
        start = time.perf_counter()
        kp, des = self.orb.detectAndCompute(grey, None)
        points = self._matched_points(kp, des)
        matched = time.perf_counter()
        track.features_s += matched - start
        if self.prev_kp is None:
            self.prev_kp, self.prev_des = kp, des
            track.frame_indices.append(index)
            track.rotations.append(np.eye(3))
            track.positions.append(np.zeros(3))
            return False
        stepped = points is not None and self._pose(index, *points)
        track.pose_s += time.perf_counter() - matched
        if stepped:
            self.prev_kp, self.prev_des = kp, des
        return stepped

    def _matched_points(self, kp, des) -> tuple[np.ndarray, np.ndarray] | None:
        """``(pts1, pts2)`` of the cross-checked matches with the previous frame; None where they ``continue``."""
        if self.prev_kp is None or des is None or self.prev_des is None:
            return None
        matches = self.matcher.match(self.prev_des, des)
        if len(matches) < 8:
            return None
        pts1 = np.float32([self.prev_kp[m.queryIdx].pt for m in matches])
        pts2 = np.float32([kp[m.trainIdx].pt for m in matches])
        return pts1, pts2

    def _pose(self, index: int, pts1: np.ndarray, pts2: np.ndarray) -> bool:
        """Their essential matrix and pose step; appends a pose unless they would ``continue``."""
        essential, _ = cv2.findEssentialMat(pts2, pts1, self.k, method=cv2.RANSAC, threshold=1.0)
        if essential is None:
            return False
        _, rotation, translation, _ = cv2.recoverPose(essential, pts2, pts1, self.k)
        track = self.track
        track.rotations.append(track.rotations[-1] @ rotation)
        track.positions.append(track.rotations[-2] @ translation.ravel() + track.positions[-1])
        track.frame_indices.append(index)
        return True


def reference_odometry(frames: Iterable[tuple[int, torch.Tensor]], intrinsics: np.ndarray) -> ReferenceTrack:
    """Run the authors' odometry over sampled frames.

    Args:
        frames: ``(source index, uint8 RGB (3, H, W))`` of every sampled frame, the first one first.
        intrinsics: ``(3, 3)`` camera matrix they are given.

    Returns:
        The chained poses; on an OpenCV exception, what was chained so far with ``error`` set.
    """
    odometry = ReferenceOdometry(intrinsics)
    track = odometry.track
    try:
        for index, frame in frames:
            start = time.perf_counter()
            odometry.update(index, _grey(frame))
            track.compute_s += time.perf_counter() - start
    except Exception as exc:  # their try/except around the whole video
        track.error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return track
