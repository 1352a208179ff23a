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

__all__ = ["KITTI_INTRINSICS", "ReferenceTrack", "reference_odometry"]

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
    """

    frame_indices: list[int] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    sampled: int = 0
    error: str | None = None
    compute_s: float = 0.0


def _grey(frame: torch.Tensor) -> np.ndarray:
    """uint8 RGB ``(3, H, W)`` -> uint8 ``(H, W)``, as their ``cvtColor(BGR2GRAY)`` of a decoded frame."""
    return cv2.cvtColor(np.ascontiguousarray(frame.permute(1, 2, 0).numpy()), cv2.COLOR_RGB2GRAY)


def reference_odometry(frames: Iterable[tuple[int, torch.Tensor]], intrinsics: np.ndarray) -> ReferenceTrack:
    """Run the authors' odometry over sampled frames.

    Args:
        frames: ``(source index, uint8 RGB (3, H, W))`` of every sampled frame, the first one first.
        intrinsics: ``(3, 3)`` camera matrix they are given.

    Returns:
        The chained poses; on an OpenCV exception, what was chained so far with ``error`` set.
    """
    track = ReferenceTrack()
    k = np.asarray(intrinsics, dtype=np.float64)
    orb = cv2.ORB_create(2000)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    prev_kp = prev_des = None
    try:
        for index, frame in frames:
            track.sampled += 1
            start = time.perf_counter()
            kp, des = orb.detectAndCompute(_grey(frame), None)
            if prev_kp is None:
                prev_kp, prev_des = kp, des
                track.frame_indices.append(index)
                track.rotations.append(np.eye(3))
                track.positions.append(np.zeros(3))
            elif des is not None and prev_des is not None:
                _step(track, index, kp, des, prev_kp, prev_des, matcher, k)
                if track.frame_indices[-1] == index:
                    prev_kp, prev_des = kp, des
            track.compute_s += time.perf_counter() - start
    except Exception as exc:  # their try/except around the whole video
        track.error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return track


def _step(track: ReferenceTrack, index: int, kp, des, prev_kp, prev_des, matcher, k: np.ndarray) -> None:
    """One of their frame-to-frame steps; appends a pose unless they would ``continue``."""
    matches = matcher.match(prev_des, des)
    if len(matches) < 8:
        return
    pts1 = np.float32([prev_kp[m.queryIdx].pt for m in matches])
    pts2 = np.float32([kp[m.trainIdx].pt for m in matches])
    essential, _ = cv2.findEssentialMat(pts2, pts1, k, method=cv2.RANSAC, threshold=1.0)
    if essential is None:
        return
    _, rotation, translation, _ = cv2.recoverPose(essential, pts2, pts1, k)
    track.rotations.append(track.rotations[-1] @ rotation)
    track.positions.append(track.rotations[-2] @ translation.ravel() + track.positions[-1])
    track.frame_indices.append(index)
