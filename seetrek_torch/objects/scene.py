"""The objects of a video: its boxes lifted to 3D (:mod:`.lifting`) and merged into instances (:mod:`.instances`)."""

from __future__ import annotations

import warnings

import torch

from ..semantics.boxes import Boxes
from .instances import ObjectInstance, merge_detections
from .lifting import lift_boxes

__all__ = ["find_objects", "moved_objects", "NESTED"]

NESTED = 0.6  # a box of a class covering this share of a better box of its class in the frame is part of it


def find_objects(boxes: Boxes, rotations: torch.Tensor, centers: torch.Tensor, usable: torch.Tensor,
                 points: list[tuple[int, torch.Tensor]], intrinsics: torch.Tensor,
                 frame_numbers: torch.Tensor, name: str) -> list[ObjectInstance]:
    """Object instances in the world frame and scale of ``centers``.

    Args:
        boxes: the video's boxes; rotations (M, 3, 3), centers (M, 3), usable (M,) bool: the sampled frames'
            poses; points: the odometry's ``(sampled frame, (P, 3))`` world points; intrinsics: (3, 3) of the
            shown frames; frame_numbers: (M,) source frame numbers; name: the video, for warnings.
    """
    positions, lifted = lift_boxes(boxes, rotations, centers, usable, points, intrinsics)
    lifted &= _distinct(boxes)
    if len(boxes) and not bool(lifted.any()):
        warnings.warn(f"{name}: none of its {len(boxes)} boxes holds enough triangulated points to be placed in "
                      "3D; it has no objects", stacklevel=3)
        return []
    keep = lifted.nonzero().flatten()
    distances = (positions[keep] - centers[boxes.frame[keep]]).norm(dim=1)
    return merge_detections([boxes.label[i] for i in keep.tolist()], positions[keep], boxes.frame[keep],
                            boxes.score[keep], distances, frame_numbers)


def moved_objects(objects: list[ObjectInstance], scale: float, rotation: torch.Tensor,
                  translation: torch.Tensor) -> list[ObjectInstance]:
    """The instances carried by the similarity ``x -> scale R x + t`` (onto known poses' metres)."""
    return [ObjectInstance(o.label, (scale * rotation @ o.position.double() + translation).float(), o.frames, o.score)
            for o in objects]


def _distinct(boxes: Boxes) -> torch.Tensor:
    """(D,) bool: boxes that are not a part of a better-scored box of their class in their frame.

    The detector gives an object cut by the image edge two boxes at times (the whole and a part); as two
    boxes of a class in one frame are two objects to the merging, the part would count as another one.
    """
    keep = torch.ones(len(boxes), dtype=torch.bool)
    for frame in boxes.frame.unique().tolist():
        here = (boxes.frame == frame).nonzero().flatten().tolist()
        for a in here:
            for b in here:
                if a != b and boxes.label[a] == boxes.label[b] and (boxes.score[b], -b) > (boxes.score[a], -a):
                    if _covered(boxes.xyxy[a], boxes.xyxy[b]) >= NESTED:
                        keep[a] = False
    return keep


def _covered(part: torch.Tensor, whole: torch.Tensor) -> float:
    """The share of ``part``'s area inside ``whole`` (xyxy boxes)."""
    width = (torch.minimum(part[2], whole[2]) - torch.maximum(part[0], whole[0])).clamp(min=0)
    height = (torch.minimum(part[3], whole[3]) - torch.maximum(part[1], whole[1])).clamp(min=0)
    area = (part[2] - part[0]).clamp(min=0) * (part[3] - part[1]).clamp(min=0)
    return float(width * height / area) if float(area) > 0 else 1.0
