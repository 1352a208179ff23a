"""Video -> VideoAnalysis: one streaming pass of detection and odometry over the sampled frames."""

from __future__ import annotations

from contextlib import nullcontext
from typing import Optional

import torch
import torch.nn.functional as F

from .config import SeeTrekConfig
from .errors import VideoReadError
from .features import BinaryFeatures
from .intrinsics import parse_intrinsics, scale_intrinsics
from .odometry import Odometry
from .results import VideoAnalysis

__all__ = ["odometry_size", "grey_frames", "analyze_source"]


def odometry_size(height: int, width: int, max_width: int) -> tuple[int, int]:
    """(h, w) of the odometry frames: the source, downscaled once when wider than ``max_width``."""
    if width <= max_width:
        return height, width
    return max(1, round(height * max_width / width)), max_width


def grey_frames(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 RGB (B, 3, H, W) -> float grey (B, 1, h, w) in [0, 1] (BT.601 luma, area-averaged)."""
    weights = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    grey = (frames.float() * weights).sum(1, keepdim=True) / 255.0
    if tuple(grey.shape[-2:]) != tuple(size):
        grey = F.interpolate(grey, size=size, mode="bilinear", antialias=True, align_corners=False)
    return grey


def analyze_source(source, config: SeeTrekConfig, detector, features: BinaryFeatures, progress=None) -> VideoAnalysis:
    """Detect classes and track the camera over every ``config.interval``-th frame of ``source``.

    Args:
        source: an open :class:`~seetrek_torch.video.VideoSource`.
        config: the settings.
        detector: a :class:`~seetrek_torch.detection.Detector`.
        features: the odometry feature extractor.
        progress: optional tqdm-like bar, advanced by source frames.
    """
    info = source.info
    intrinsics = parse_intrinsics(config.intrinsics, info.height, info.width, config.fov_degrees)
    size = odometry_size(info.height, info.width, config.odometry_width)
    odometry = Odometry(scale_intrinsics(intrinsics, size[1] / info.width, size[0] / info.height))
    indices, rotations, centers, status, class_sets = [], [], [], [], []
    with torch.inference_mode(), (progress if progress is not None else nullcontext()):
        for chunk_indices, frames in source.iter_sampled(config.interval, config.chunk_size):
            class_sets.extend(detector.class_sets(frames))
            found = features(grey_frames(frames, size))
            for b in range(frames.shape[0]):
                keep = found["mask"][b]
                rotation, center, step = odometry.update(found["keypoints"][b][keep], found["descriptors"][b][keep])
                rotations.append(rotation)
                centers.append(center)
                status.append(int(step))
            indices.append(chunk_indices)
            if progress is not None:
                progress.update(int(frames.shape[0]) * config.interval)
    if not indices:
        raise VideoReadError(f"{info.name}: no frames could be decoded")
    return VideoAnalysis(
        frame_indices=torch.cat(indices).long(),
        positions=torch.stack(centers).float(),
        rotations=torch.stack(rotations).float(),
        step_status=torch.tensor(status, dtype=torch.int8),
        class_sets=class_sets,
        fps=float(info.fps),
        num_frames=int(source.info.num_frames),
        size=(int(info.height), int(info.width)),
        intrinsics=intrinsics,
    )
