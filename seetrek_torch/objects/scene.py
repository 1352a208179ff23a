"""The objects of a video: its boxes lifted to 3D (:mod:`.lifting`) and merged into instances (:mod:`.instances`)."""

from __future__ import annotations

import warnings
from typing import Optional

import torch

from ..semantics.boxes import Boxes
from .appearance import BoxViews, FrameFeatures
from .instances import ObjectInstance, merge_detections
from .lifting import lift_boxes

__all__ = ["find_objects", "moved_objects", "NESTED", "EDGE"]

NESTED = 0.6  # of two boxes of a class in a frame, one covering this share of the other: one object
EDGE = 2.0  # pixels from the image's edge within which a box touches it


def find_objects(boxes: Boxes, rotations: torch.Tensor, centers: torch.Tensor, usable: torch.Tensor,
                 points: list[tuple[int, torch.Tensor]], intrinsics: torch.Tensor,
                 frame_numbers: torch.Tensor, size: tuple[int, int], name: str,
                 features: Optional[FrameFeatures] = None) -> list[ObjectInstance]:
    """Object instances in the world frame and scale of ``centers``.

    Args:
        boxes: the video's boxes; rotations (M, 3, 3), centers (M, 3), usable (M,) bool: the sampled frames'
            poses; points: the odometry's ``(sampled frame, (P, 3))`` world points; intrinsics: (3, 3) of the
            shown frames; frame_numbers: (M,) source frame numbers; size: (H, W) of the shown frames; name: the
            video, for warnings; features: the keypoints of the sampled frames, to know an object seen again
            after the path has drifted (:mod:`.appearance`), or None.
    """
    positions, lifted = lift_boxes(boxes, rotations, centers, usable, points, intrinsics)
    lifted &= _distinct(boxes, size)
    if len(boxes) and not bool(lifted.any()):
        warnings.warn(f"{name}: none of its {len(boxes)} boxes holds enough triangulated points to be placed in "
                      "3D; it has no objects", stacklevel=3)
        return []
    keep = lifted.nonzero().flatten()
    distances = (positions[keep] - centers[boxes.frame[keep]]).norm(dim=1)
    alike = None
    if features is not None:
        views = BoxViews(features, boxes)

        def alike(group_a: list[int], group_b: list[int]) -> bool:
            return views.alike(keep[group_a].tolist(), keep[group_b].tolist())
    return merge_detections([boxes.label[i] for i in keep.tolist()], positions[keep], boxes.frame[keep],
                            boxes.score[keep], distances, frame_numbers, alike)


def moved_objects(objects: list[ObjectInstance], scale: float, rotation: torch.Tensor,
                  translation: torch.Tensor) -> list[ObjectInstance]:
    """The instances carried by the similarity ``x -> scale R x + t`` (onto known poses' metres)."""
    return [ObjectInstance(o.label, (scale * rotation @ o.position.double() + translation).float(), o.frames, o.score)
            for o in objects]


def _distinct(boxes: Boxes, size: tuple[int, int]) -> torch.Tensor:
    """(D,) bool: boxes that are not a part of a better-scored box of their class in their frame.

    The detector gives one object two boxes at times, the whole and a part, or, where the image edge cuts it,
    a sliver along the edge beside the rest; as two boxes of a class in one frame are two objects to the
    merging, the part would count as another one. A box is a part of a better one when either covers
    ``NESTED`` of the other, or when they overlap and one of them touches the image's edge.
    """
    height, width = size
    on_edge = ((boxes.xyxy[:, 0] <= EDGE) | (boxes.xyxy[:, 1] <= EDGE) | (boxes.xyxy[:, 2] >= width - EDGE)
               | (boxes.xyxy[:, 3] >= height - EDGE))
    keep = torch.ones(len(boxes), dtype=torch.bool)
    for frame in boxes.frame.unique().tolist():
        here = (boxes.frame == frame).nonzero().flatten().tolist()
        for a in here:
            for b in here:
                if a == b or boxes.label[a] != boxes.label[b] or (boxes.score[b], -b) <= (boxes.score[a], -a):
                    continue
                covered = max(_covered(boxes.xyxy[a], boxes.xyxy[b]), _covered(boxes.xyxy[b], boxes.xyxy[a]))
                if covered >= NESTED or (covered > 0 and bool(on_edge[a] | on_edge[b])):
                    keep[a] = False
    return keep


def _covered(part: torch.Tensor, whole: torch.Tensor) -> float:
    """The share of ``part``'s area inside ``whole`` (xyxy boxes)."""
    width = (torch.minimum(part[2], whole[2]) - torch.maximum(part[0], whole[0])).clamp(min=0)
    height = (torch.minimum(part[3], whole[3]) - torch.maximum(part[1], whole[1])).clamp(min=0)
    area = (part[2] - part[0]).clamp(min=0) * (part[3] - part[1]).clamp(min=0)
    return float(width * height / area) if float(area) > 0 else 1.0
