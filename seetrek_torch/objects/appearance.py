"""What a detection looks like: the odometry's keypoints in its box, to know an object seen again.

Walked round a room and back to its start, the camera meets the first objects again, and the odometry's
path has drifted meanwhile: their second sightings land metres from the first, further than two objects
of a class often stand apart, so their positions cannot tell a return from a second object. Their looks
can: the keypoints of two views of one object match, and the matches sit at the same place in both boxes
(a share of each box's width and height, which the distance and the viewpoint change little), where two
objects of a class (two different cats, or one cat's photo and its mirror image) give a match or two at
random places. Two identical objects (a set of chairs) look alike too; they are told apart when some frame
shows both.
"""

from __future__ import annotations

import torch

from ..geometry.matching import match_features
from ..semantics.boxes import Boxes

__all__ = ["FrameFeatures", "BoxViews", "MATCHES", "VIEWS"]

MATCHES = 5  # matches at one place in both boxes that make two detections one object
VIEWS = 8  # detections of an instance compared, spread over the frames it was seen in
RATIO, MAX_HAMMING = 0.8, 0.25  # the matcher's ratio test and Hamming bound (a share of the bits)
PLACE = 0.15  # two matched keypoints are at one place when their box coordinates differ by less
_BIT_WEIGHTS = 2 ** torch.arange(8, dtype=torch.uint8)


class FrameFeatures:
    """The keypoints and descriptors of every sampled frame, descriptors packed 8 bits to a byte (~40 kB a
    frame at 1,000 keypoints).

    Args:
        scale: (x, y) from the keypoints' pixels to the shown frames' (the odometry's frames are smaller).
    """

    def __init__(self, scale: tuple[float, float]) -> None:
        self.scale = torch.tensor(scale, dtype=torch.float32)
        self._keypoints: list[torch.Tensor] = []
        self._packed: list[torch.Tensor] = []

    def add(self, keypoints: torch.Tensor, descriptors: torch.Tensor) -> None:
        """The next sampled frame's (N, 2) x, y keypoints and (N, D) +-1 descriptors (D a multiple of 8)."""
        bits = (descriptors > 0).reshape(descriptors.shape[0], -1, 8).to(torch.uint8)
        self._keypoints.append(keypoints.float() * self.scale)
        self._packed.append((bits * _BIT_WEIGHTS).sum(dim=2, dtype=torch.uint8))

    def in_box(self, frame: int, xyxy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The keypoints of sampled frame ``frame`` inside the box (4,) xyxy in shown-frame pixels.

        Returns:
            (n, 2) float32 places in the box (0 to 1 across its width and height) and (n, D) float32 +-1
            descriptors.
        """
        keypoints = self._keypoints[frame]
        inside = ((keypoints >= xyxy[:2]) & (keypoints <= xyxy[2:])).all(dim=1)
        size = (xyxy[2:] - xyxy[:2]).clamp(min=1.0)
        packed = self._packed[frame][inside]
        bits = ((packed[:, :, None] & _BIT_WEIGHTS) > 0).reshape(packed.shape[0], packed.shape[1] * 8)
        return (keypoints[inside] - xyxy[:2]) / size, bits.float() * 2 - 1


class BoxViews:
    """Which detections of a video show one object, by the keypoints in their boxes.

    Args:
        features: the video's :class:`FrameFeatures`; boxes: its boxes.
    """

    def __init__(self, features: FrameFeatures, boxes: Boxes) -> None:
        self.features, self.boxes = features, boxes
        self._views: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def view(self, box: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 2) places in the box and (n, D) descriptors of box ``box``'s keypoints."""
        if box not in self._views:
            self._views[box] = self.features.in_box(int(self.boxes.frame[box]), self.boxes.xyxy[box])
        return self._views[box]

    def alike(self, group_a: list[int], group_b: list[int]) -> bool:
        """Whether some box of ``group_a`` and some of ``group_b`` (box indices) show one object: ``MATCHES``
        of their keypoints match at one place in both (see the module's docstring); up to ``VIEWS`` boxes
        of each group, spread over its frames, are compared."""
        views_a, views_b = self._best(group_a), self._best(group_b)
        for places_a, descriptors_a in views_a:
            for places_b, descriptors_b in views_b:
                pairs = match_features(descriptors_a, descriptors_b, RATIO, MAX_HAMMING)
                moved = (places_a[pairs[:, 0]] - places_b[pairs[:, 1]]).norm(dim=1)
                if int((moved < PLACE).sum()) >= MATCHES:
                    return True
        return False

    def _best(self, group: list[int]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Up to ``VIEWS`` views spread evenly over the group's frames, of those with keypoints enough."""
        views = [view for view in map(self.view, sorted(group, key=lambda box: int(self.boxes.frame[box])))
                 if len(view[0]) >= MATCHES]
        if len(views) <= VIEWS:
            return views
        return [views[round(i * (len(views) - 1) / (VIEWS - 1))] for i in range(VIEWS)]
