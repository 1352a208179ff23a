"""Detector boxes lifted to 3D: the depth of the odometry's triangulated points that fall in each box.

A box's position is the point on the ray through its centre at the depth of the nearest quarter of the
points that project into its middle (the central half of its width and height), or into the whole box where
its middle holds too few (a smooth object: a cup's plain side has no corners to triangulate). The box's
middle keeps points of its neighbours out; the near quantile keeps points of the background seen through or
around the object out (a wall behind a board), without needing as many points as a clustering would.
"""

from __future__ import annotations

import torch

from ..semantics.boxes import Boxes

__all__ = ["lift_boxes"]

NEAR_QUANTILE = 0.25  # the object's surface is the nearest thing in its box
SHARES = (0.5, 1.0)  # the shares of the box's width and height whose points count, tried in turn
MIN_POINTS = 5  # fewer points in a box give no depth
WINDOW = 12  # sampled frames either side whose keyframes' points are projected into a frame


def lift_boxes(boxes: Boxes, rotations: torch.Tensor, centers: torch.Tensor, usable: torch.Tensor,
               points: list[tuple[int, torch.Tensor]], intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The 3D position of every box whose frame has a pose and enough points in the box's middle.

    Args:
        boxes: D boxes in shown-frame pixels.
        rotations: (M, 3, 3) camera-to-world of the sampled frames; centers: (M, 3).
        usable: (M,) bool, frames whose pose is known (not held).
        points: ``(sampled frame, (P, 3) world points)`` of each keyframe with triangulated depths.
        intrinsics: (3, 3) camera matrix of the shown frames.

    Returns:
        positions (D, 3) float32 in the world frame of ``centers`` (zero where not lifted), and
        lifted (D,) bool; never NaN.
    """
    positions = torch.zeros(len(boxes), 3)
    lifted = torch.zeros(len(boxes), dtype=torch.bool)
    if not len(boxes) or not points:
        return positions, lifted
    keyframes = torch.tensor([frame for frame, _ in points])
    k = intrinsics.double()
    k_inv = torch.linalg.inv(k)
    for frame in boxes.frame.unique().tolist():
        if not bool(usable[frame]):
            continue
        near = ((keyframes - frame).abs() <= WINDOW).nonzero().flatten().tolist()
        if not near:
            continue
        rotation, center = rotations[frame].double(), centers[frame].double()
        cloud = torch.cat([points[i][1] for i in near]).double()
        in_camera = (cloud - center) @ rotation  # R^T (X - c), row by row
        ahead = in_camera[:, 2] > 1e-9
        in_camera = in_camera[ahead]
        pixels = (in_camera / in_camera[:, 2:]) @ k.T
        for index in (boxes.frame == frame).nonzero().flatten().tolist():
            depth = _box_depth(boxes.xyxy[index].double(), pixels, in_camera[:, 2])
            if depth is None:
                continue
            x1, y1, x2, y2 = boxes.xyxy[index].double().tolist()
            ray = k_inv @ torch.tensor([(x1 + x2) / 2, (y1 + y2) / 2, 1.0], dtype=torch.float64)
            positions[index] = (rotation @ (ray * depth) + center).float()
            lifted[index] = True
    return positions, lifted


def _box_depth(xyxy: torch.Tensor, pixels: torch.Tensor, depths: torch.Tensor):
    """The near-quantile depth of the points projecting into the box's middle, else into the whole box; None
    with too few in both."""
    middle = (xyxy[:2] + xyxy[2:]) / 2
    for share in SHARES:
        half = (xyxy[2:] - xyxy[:2]) * share / 2
        inside = ((pixels[:, :2] - middle).abs() <= half).all(dim=1)
        if int(inside.sum()) >= MIN_POINTS:
            return float(torch.quantile(depths[inside], NEAR_QUANTILE))
    return None
