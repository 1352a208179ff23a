"""Detections of one object across frames merged into one instance, by class and 3D position.

Greedy in time order: a detection joins the nearest instance of its class within the merge radius that
has no detection of its frame yet (two boxes of a class in one frame are two objects), else starts one.
The radius is a share of the median distance from the camera to the lifted detections, so it scales
with the path (relative scale) and needs no metric units. Instances of a class that end up within the
radius of each other and that fewer than ``TOGETHER`` frames show side by side are then joined (one frame
with two boxes of one object must not split it for good), and so are those, anywhere, that share no frame
and look alike (:mod:`.appearance`: an object met again after the path has drifted); such an instance is
placed where it was first seen, as the odometry's drift grows along the path. An instance seen in fewer
than ``MIN_FRAMES`` frames is dropped as a stray detection.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

import torch

__all__ = ["ObjectInstance", "merge_detections", "MERGE_FRACTION", "MIN_FRAMES", "TOGETHER"]

MERGE_FRACTION = 0.3  # merge radius over the median camera-to-detection distance
MIN_FRAMES = 2
TOGETHER = 2  # frames that show two instances of a class side by side keep them apart


@dataclass
class ObjectInstance:
    """One object of the scene.

    Attributes:
        label: COCO class name.
        position: (3,) float32 in the frame and units of ``VideoAnalysis.positions``.
        frames: (n,) long source frame numbers it was detected in.
        score: mean detector confidence of its detections.
    """

    label: str
    position: torch.Tensor
    frames: torch.Tensor
    score: float

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "position": self.position.tolist(), "frames": self.frames.tolist(),
                "score": float(self.score)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ObjectInstance":
        return cls(data["label"], torch.tensor(data["position"], dtype=torch.float32).reshape(3),
                   torch.tensor(data["frames"], dtype=torch.long).reshape(-1), float(data["score"]))


def merge_detections(labels: list[str], positions: torch.Tensor, frames: torch.Tensor, scores: torch.Tensor,
                     distances: torch.Tensor, frame_numbers: torch.Tensor,
                     alike: Optional[Callable[[list[int], list[int]], bool]] = None) -> list[ObjectInstance]:
    """Instances from lifted detections.

    Args:
        labels: D class names.
        positions: (D, 3) float32 lifted positions.
        frames: (D,) long sampled-frame positions of the detections.
        scores: (D,) float32 confidences.
        distances: (D,) camera-to-detection distances, for the merge radius.
        frame_numbers: (M,) long source frame numbers of the sampled frames.
        alike: whether two groups of detections (indices into the above) show one object by their looks;
            None: by their positions alone.

    Returns:
        the instances, by class name, then in the order they were first seen.
    """
    if not labels:
        return []
    radius = MERGE_FRACTION * float(distances.median())
    members: list[list[int]] = []
    kinds: list[str] = []
    sums: list[torch.Tensor] = []  # running sums of the members' positions, for the centroids
    seen: list[set] = []  # the frames each instance has a detection in
    for index in sorted(range(len(labels)), key=lambda i: (int(frames[i]), i)):
        frame, best, best_distance = int(frames[index]), None, radius
        for instance, kind in enumerate(kinds):
            if kind != labels[index] or frame in seen[instance]:
                continue
            distance = float((sums[instance] / len(members[instance]) - positions[index]).norm())
            if distance <= best_distance:
                best, best_distance = instance, distance
        if best is None:
            kinds.append(labels[index])
            members.append([])
            sums.append(torch.zeros(3, dtype=torch.float64))
            seen.append(set())
            best = len(kinds) - 1
        members[best].append(index)
        sums[best] += positions[index].double()
        seen[best].add(frame)
    kinds, members, seen, placed = _joined(kinds, members, seen, positions, radius, alike)
    found = []
    for kind, group, where, place in zip(kinds, members, seen, placed):
        if len(where) < MIN_FRAMES:
            continue
        found.append(ObjectInstance(kind, positions[place].median(dim=0).values.float(),
                                    frame_numbers[sorted(where)], float(scores[group].mean())))
    return sorted(found, key=lambda o: (o.label, int(o.frames[0])))


def _joined(kinds: list[str], members: list[list[int]], seen: list[set], positions: torch.Tensor, radius: float,
            alike: Optional[Callable[[list[int], list[int]], bool]]
            ) -> tuple[list[str], list[list[int]], list[set], list[list[int]]]:
    """Instances of a class joined, nearest first: those whose centroids lie within ``radius`` and that fewer
    than ``TOGETHER`` frames show together, then those that look ``alike`` and share no frame.

    The greedy pass splits an object whose early detections lay apart (a first, poorly triangulated view)
    from the rest; joined, the centroids settle. Returns the instances and, per instance, the detections
    that place it: all of them, except that of two groups joined by their looks only the first seen's.
    """
    unlike: set[tuple[tuple[int, ...], tuple[int, ...]]] = set()  # pairs of groups found to look different

    def looks_alike(a: int, b: int) -> bool:
        key = (tuple(members[a]), tuple(members[b]))
        if key in unlike:
            return False
        if alike(members[a], members[b]):
            return True
        unlike.add(key)
        return False

    placing = [list(group) for group in members]
    while True:
        centroids = [positions[group].double().mean(dim=0) for group in members]
        pairs = sorted((float((centroids[a] - centroids[b]).norm()), a, b)
                       for a in range(len(kinds)) for b in range(a + 1, len(kinds))
                       if kinds[a] == kinds[b] and len(seen[a] & seen[b]) < TOGETHER)
        join = next(((a, b) for distance, a, b in pairs if distance <= radius), None)
        near = join is not None
        if not near and alike is not None:
            join = next(((a, b) for _, a, b in pairs if not (seen[a] & seen[b]) and looks_alike(a, b)), None)
        if join is None:
            return kinds, members, seen, placing
        a, b = join
        if near:
            placing[a] += placing[b]
        elif min(seen[b]) < min(seen[a]):
            placing[a] = placing[b]
        members[a] += members[b]
        seen[a] |= seen[b]
        del kinds[b], members[b], seen[b], placing[b]
