"""Result dataclasses: the question-independent VideoAnalysis and the encoded SeeTrekResult."""

from __future__ import annotations

import base64
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Optional

import torch

from ..encoding.png import decode_png, encode_png
from ..errors import InputError
from ..geometry.odometry import StepStatus
from ..objects.instances import ObjectInstance
from ..semantics.boxes import Boxes

__all__ = ["VideoAnalysis", "SeeTrekResult", "ANALYSIS_VERSION", "UNITS"]

UNITS = ("relative", "metres")
ANALYSIS_VERSION = 5  # 2: the detected mask; 3: detection counts; 4: boxes, objects, units; 5: frame times


@dataclass
class VideoAnalysis:
    """Everything See&Trek extracts from a video before any question is asked.

    Attributes:
        frame_indices: (M,) long source frame numbers of the sampled frames.
        positions: (M, 3) float32 camera centres in the world frame of the first sampled camera
            (x right, y down, z forward; its pose is the identity).
        rotations: (M, 3, 3) float32 camera-to-world rotations.
        step_status: (M,) int8 :class:`~seetrek_torch.geometry.odometry.StepStatus` of each frame's pose.
        class_sets: M frozensets of detected COCO class names (empty where no detection ran).
        fps: frames per second of the source.
        num_frames: number of decoded source frames.
        size: (H, W) of the source frames.
        intrinsics: (3, 3) float64 camera matrix at source resolution.
        detected: (M,) bool, the frames the detector ran on (all unless ``detection_stride`` > 1);
            None means all.
        detection_counts: (M,) long number of detections (boxes) in each frame, 0 where no detection ran;
            what ``selection="authors"`` ranks frames by. None: not recorded (an analysis built by hand).
        boxes: every box of the detected frames (:class:`~seetrek_torch.semantics.boxes.Boxes`: sampled
            frame, ``xyxy`` in shown-frame pixels, score, class name); None: not recorded.
        objects: the object instances in 3D (``objects=True``, :class:`~seetrek_torch.objects.instances.ObjectInstance`:
            class, position in the frame and units of ``positions``, source frames seen in, score); None: not asked for.
        units: ``"relative"`` (odometry: the path up to scale) or ``"metres"`` (known poses were given).
        frame_times: (M,) float64 seconds from the source's first frame at which each sampled frame is shown
            (:meth:`~seetrek_torch.video.VideoSource.frame_times`: its timestamp, uneven at a variable frame
            rate); None given: ``frame_indices / fps``. What ``bounds`` and the times of known poses refer to.
        timings: seconds spent per stage of the analysis pass (informative, not compared).
    """

    frame_indices: torch.Tensor
    positions: torch.Tensor
    rotations: torch.Tensor
    step_status: torch.Tensor
    class_sets: list
    fps: float
    num_frames: int
    size: tuple
    intrinsics: torch.Tensor
    detected: Optional[torch.Tensor] = None
    detection_counts: Optional[torch.Tensor] = None
    boxes: Optional[Boxes] = None
    objects: Optional[list] = None
    units: str = "relative"
    frame_times: Optional[torch.Tensor] = None
    timings: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        m = len(self)
        if self.detected is None:
            self.detected = torch.ones(m, dtype=torch.bool)
        if self.detected.dtype != torch.bool or tuple(self.detected.shape) != (m,):
            raise InputError(f"VideoAnalysis: detected must be a ({m},) bool tensor, "
                             f"got {self.detected.dtype} {tuple(self.detected.shape)}")
        counts = self.detection_counts
        if counts is not None and (counts.dtype != torch.long or tuple(counts.shape) != (m,)):
            raise InputError(f"VideoAnalysis: detection_counts must be None or a ({m},) long tensor, "
                             f"got {counts.dtype} {tuple(counts.shape)}")
        if self.boxes is not None and len(self.boxes) and int(self.boxes.frame.max()) >= m:
            raise InputError(f"VideoAnalysis: a box lies on sampled frame {int(self.boxes.frame.max())} of {m}")
        if self.units not in UNITS:
            raise InputError(f"VideoAnalysis: units must be one of {UNITS}, got {self.units!r}")
        if self.frame_times is None:
            self.frame_times = self.frame_indices.double() / self.fps
        times = self.frame_times
        if times.dtype != torch.float64 or tuple(times.shape) != (m,) or not bool(torch.isfinite(times).all()):
            raise InputError(f"VideoAnalysis: frame_times must be a ({m},) finite float64 tensor, "
                             f"got {times.dtype} {tuple(times.shape)}")

    def object_counts(self) -> dict[str, int]:
        """Object instances per class name (``objects=True``); empty when objects were not asked for."""
        return dict(Counter(instance.label for instance in self.objects or []))

    @property
    def step_ok(self) -> torch.Tensor:
        """(M,) bool: frames whose pose is known (estimated, rotation-only or the first)."""
        return self.step_status != int(StepStatus.HELD)

    def __len__(self) -> int:
        return int(self.frame_indices.shape[0])

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe and lossless (float32 values survive a float64 text round-trip exactly)."""
        return {
            "version": ANALYSIS_VERSION,
            "frame_indices": self.frame_indices.tolist(),
            "positions": self.positions.tolist(),
            "rotations": self.rotations.tolist(),
            "step_status": self.step_status.tolist(),
            "class_sets": [sorted(s) for s in self.class_sets],
            "fps": float(self.fps),
            "num_frames": int(self.num_frames),
            "size": [int(s) for s in self.size],
            "intrinsics": self.intrinsics.tolist(),
            "detected": self.detected.tolist(),
            "detection_counts": None if self.detection_counts is None else self.detection_counts.tolist(),
            "boxes": None if self.boxes is None else self.boxes.to_dict(),
            "objects": None if self.objects is None else [instance.to_dict() for instance in self.objects],
            "units": self.units,
            "frame_times": self.frame_times.tolist(),
            "timings": {k: float(v) for k, v in self.timings.items()},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "VideoAnalysis":
        if data.get("version") != ANALYSIS_VERSION:
            raise InputError(f"VideoAnalysis version {data.get('version')!r} is not {ANALYSIS_VERSION}")
        m = len(data["frame_indices"])
        return cls(
            frame_indices=torch.tensor(data["frame_indices"], dtype=torch.long).reshape(m),
            positions=torch.tensor(data["positions"], dtype=torch.float32).reshape(m, 3),
            rotations=torch.tensor(data["rotations"], dtype=torch.float32).reshape(m, 3, 3),
            step_status=torch.tensor(data["step_status"], dtype=torch.int8).reshape(m),
            class_sets=[frozenset(s) for s in data["class_sets"]],
            fps=float(data["fps"]),
            num_frames=int(data["num_frames"]),
            size=tuple(int(s) for s in data["size"]),
            intrinsics=torch.tensor(data["intrinsics"], dtype=torch.float64),
            detected=torch.tensor(data["detected"], dtype=torch.bool).reshape(m),
            detection_counts=None if data["detection_counts"] is None
            else torch.tensor(data["detection_counts"], dtype=torch.long).reshape(m),
            boxes=None if data["boxes"] is None else Boxes.from_dict(data["boxes"]),
            objects=None if data["objects"] is None else [ObjectInstance.from_dict(o) for o in data["objects"]],
            units=data["units"],
            frame_times=torch.tensor(data["frame_times"], dtype=torch.float64).reshape(m),
            timings=dict(data.get("timings", {})),
        )


def _png(image: torch.Tensor) -> str:
    return base64.b64encode(encode_png(image)).decode("ascii")


def _unpng(text: str) -> torch.Tensor:
    return decode_png(base64.b64decode(text))


@dataclass
class SeeTrekResult:
    """The See&Trek spatial prompt of one video and question.

    Attributes:
        keyframes: (K, 3, H, W) uint8 RGB keyframes with their markers.
        keyframe_indices: (K,) long source frame numbers of the keyframes.
        bev: (3, H, W) uint8 bird's-eye-view trajectory image.
        trajectory_3d: (3, H, W) uint8 3D trajectory image.
        points: (K, 3) float32 keyframe camera positions relative to the first sampled camera,
            scaled so that the largest coordinate of the whole trajectory is 1.
        prompt: the text prompt (sentences, points, question).
        analysis: the VideoAnalysis it was encoded from.
    """

    keyframes: torch.Tensor
    keyframe_indices: torch.Tensor
    bev: torch.Tensor
    trajectory_3d: torch.Tensor
    points: torch.Tensor
    prompt: str
    analysis: VideoAnalysis

    def images(self) -> list[torch.Tensor]:
        """The K + 2 images in model order: keyframes, then the BEV, then the 3D view; each (3, H, W) uint8."""
        return [*self.keyframes.unbind(0), self.bev, self.trajectory_3d]

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe and lossless; images are stored as base64 PNG."""
        return {
            "keyframes": [_png(f) for f in self.keyframes],
            "keyframe_indices": self.keyframe_indices.tolist(),
            "bev": _png(self.bev),
            "trajectory_3d": _png(self.trajectory_3d),
            "points": self.points.tolist(),
            "prompt": self.prompt,
            "analysis": self.analysis.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SeeTrekResult":
        return cls(
            keyframes=torch.stack([_unpng(f) for f in data["keyframes"]]),
            keyframe_indices=torch.tensor(data["keyframe_indices"], dtype=torch.long),
            bev=_unpng(data["bev"]),
            trajectory_3d=_unpng(data["trajectory_3d"]),
            points=torch.tensor(data["points"], dtype=torch.float32).reshape(-1, 3),
            prompt=data["prompt"],
            analysis=VideoAnalysis.from_dict(data["analysis"]),
        )
