"""YOLO outputs as detections: both head layouts (end-to-end, and raw with class-wise NMS)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from ..errors import InputError

__all__ = ["Detections", "decode_predictions", "batched_nms"]

_MAX_NMS = 30000  # candidates kept before NMS, as in Ultralytics


@dataclass
class Detections:
    """Detections of one frame.

    Attributes:
        boxes: ``(n, 4)`` float32, ``x1, y1, x2, y2``.
        scores: ``(n,)`` float32 class confidences.
        classes: ``(n,)`` int64 class ids.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    classes: torch.Tensor


def _is_end2end(pred: torch.Tensor, end2end: Optional[bool]) -> bool:
    """Which layout ``pred`` has; without a hint, a last dimension of 6 means ``(B, N, 6)``.

    That rule cannot misread a ``(B, 4 + C, N)`` head: even a 32 x 32 input has 21 anchors.
    """
    if pred.dim() != 3:
        raise InputError(f"predictions must be (B, 4 + C, N) or (B, N, 6), got shape {tuple(pred.shape)}")
    if end2end is None:
        end2end = pred.shape[2] == 6
    if end2end and pred.shape[2] != 6:
        raise InputError(f"end-to-end predictions must be (B, N, 6), got shape {tuple(pred.shape)}")
    if not end2end and pred.shape[1] <= 4:
        raise InputError(f"predictions must be (B, 4 + C, N) with C >= 1, got shape {tuple(pred.shape)}")
    return end2end


def _decode_end2end(pred: torch.Tensor, confidence: float, max_det: int) -> list[Detections]:
    keep = pred[..., 4] > confidence
    return [
        Detections(rows[:, :4].float(), rows[:, 4].float(), rows[:, 5].long())
        for rows in (p[k][:max_det] for p, k in zip(pred, keep, strict=True))
    ]


def batched_nms(boxes: torch.Tensor, scores: torch.Tensor, groups: torch.Tensor, iou: float) -> torch.Tensor:
    """Greedy non-maximum suppression within each group, as ``torchvision.ops.batched_nms`` (tested equal).

    Here so that the detector does not need torchvision, whose import alone is ~190 MB of resident memory.
    In score order, a box is kept unless a kept box of its group overlaps it by IoU > ``iou``. Each kept
    box is compared with the boxes after it only, so memory stays linear in the number of boxes (up to
    ``_MAX_NMS`` at a low confidence threshold).

    Args:
        boxes: (n, 4) float x1, y1, x2, y2; scores: (n,); groups: (n,) int.

    Returns:
        (k,) long indices of the kept boxes, by decreasing score.
    """
    order = scores.argsort(descending=True)
    b = boxes[order].double().numpy()
    group = groups[order].numpy()
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    alive = np.ones(len(b), dtype=bool)
    keep = []
    for i in range(len(b)):
        if not alive[i]:
            continue
        keep.append(i)
        rest = b[i + 1 :]
        width = np.clip(np.minimum(b[i, 2], rest[:, 2]) - np.maximum(b[i, 0], rest[:, 0]), 0, None)
        height = np.clip(np.minimum(b[i, 3], rest[:, 3]) - np.maximum(b[i, 1], rest[:, 1]), 0, None)
        inter = width * height
        union = np.maximum(area[i] + area[i + 1 :] - inter, np.finfo(np.float64).tiny)
        alive[i + 1 :] &= ~((inter / union > iou) & (group[i + 1 :] == group[i]))
    return order[torch.as_tensor(keep, dtype=torch.long)]


def _decode_raw(pred: torch.Tensor, confidence: float, iou: float, max_det: int) -> list[Detections]:
    batch = pred.shape[0]
    pred = pred.float()
    # the best class of the anchors above the threshold only: amax over all anchors is a quarter of the
    # time of max with indices, and argmax, like max, picks the first class of ties
    image, anchor = torch.nonzero(pred[:, 4:].amax(dim=1) > confidence, as_tuple=True)
    rows = pred[image, :, anchor]  # (n, 4 + C)
    scores, classes = rows[:, 4:].max(dim=1)
    centre, extent = rows[:, :2], rows[:, 2:4]
    boxes = torch.cat([centre - extent / 2, centre + extent / 2], dim=1)
    # Bounds the NMS cost when a low confidence lets most anchors through.
    if scores.numel() > _MAX_NMS * batch:
        top = scores.topk(_MAX_NMS * batch).indices
        image, scores, classes, boxes = image[top], scores[top], classes[top], boxes[top]
    # One NMS call for the whole batch: the group id separates images as well as classes.
    groups = image * (pred.shape[1] - 4) + classes
    kept = batched_nms(boxes, scores, groups, iou)
    per_image = [kept[image[kept] == b][:max_det] for b in range(batch)]
    return [Detections(boxes[k], scores[k], classes[k]) for k in per_image]


def decode_predictions(
    pred: torch.Tensor,
    confidence: float = 0.25,
    iou: float = 0.7,
    max_det: int = 300,
    end2end: Optional[bool] = None,
) -> list[Detections]:
    """Detections from the raw output of a YOLO detector, in network-input pixels.

    Two layouts are understood:

    - ``(B, 4 + C, N)`` (YOLOv8/11/26 one-to-many heads): ``cx, cy, w, h`` then ``C`` class scores;
      the best class of each anchor is kept above ``confidence``, then class-wise NMS at ``iou``.
    - ``(B, N, 6)`` (end-to-end heads): ``x1, y1, x2, y2, score, class``; confidence filter only.

    Args:
        pred: ``(B, 4 + C, N)`` or ``(B, N, 6)`` float.
        confidence: scores must exceed it.
        iou: NMS IoU threshold (first layout only).
        max_det: most detections kept per frame, best first.
        end2end: the layout if known (e.g. from the model metadata); ``None`` infers it from the shape.

    Returns:
        ``B`` Detections with boxes in the coordinates of the network input.
    """
    if not isinstance(pred, torch.Tensor) or not pred.is_floating_point():
        raise InputError("predictions must be a floating-point torch.Tensor")
    if _is_end2end(pred, end2end):
        return _decode_end2end(pred, confidence, max_det)
    return _decode_raw(pred, confidence, iou, max_det)
