"""Video -> VideoAnalysis: one streaming pass of detection and odometry over the sampled frames."""

from __future__ import annotations

import time
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from typing import Optional

import torch

from ..runtime.allocator import limit_malloc_arenas, release_free_memory
from ..config import SeeTrekConfig
from ..errors import VideoReadError
from ..geometry.features import BinaryFeatures
from ..video.grey import odometry_size
from ..geometry.intrinsics import parse_intrinsics, scale_intrinsics
from ..geometry.alignment import similarity_alignment
from ..geometry.known_poses import PosesInput, sampled_poses
from ..geometry.odometry import Odometry, StepStatus
from ..objects.appearance import FrameFeatures
from ..objects.scene import find_objects, moved_objects
from ..runtime.threads import available_cores, prefetch, torch_threads
from ..semantics.boxes import Boxes
from .results import VideoAnalysis

__all__ = ["CameraTracker", "track_camera", "analyze_source"]

_TRIM_EVERY = 64  # sampled frames between heap trims: bounds the free holes at ~40 MB (640x480), < 1% of the time
# RGB bytes of a chunk at most: 4 full-HD frames. Up to ~8 chunks are in flight (decoded ahead, described,
# waiting for a detector), so at 3840x2160 chunks of 8 frames held ~1.0 GB above the models' own memory.
CHUNK_BYTES = 4 * 1920 * 1080 * 3


class CameraTracker:
    """Camera poses of a stream of sampled-frame chunks: grey frames -> features -> odometry.

    Args:
        config: the settings (intrinsics, fov_degrees, odometry_width, max_features, scale).
        height, width: source frame size.
        features: a shared feature extractor, or None to make one.

    With ``config.objects`` it keeps every sampled frame's keypoints (``appearance``), to know the objects
    seen again.
    """

    def __init__(self, config: SeeTrekConfig, height: int, width: int, features: Optional[BinaryFeatures] = None):
        self.intrinsics = parse_intrinsics(config.intrinsics, height, width, config.fov_degrees)
        self.size = odometry_size(height, width, config.odometry_width)
        self.features = features if features is not None else BinaryFeatures(max_keypoints=config.max_features)
        scaled = scale_intrinsics(self.intrinsics, self.size[1] / width, self.size[0] / height)
        self.odometry = Odometry(scaled, scale=config.scale, keep_points=config.objects)
        self.appearance = (FrameFeatures((width / self.size[1], height / self.size[0])) if config.objects
                           else None)

    def describe(self, grey: torch.Tensor) -> dict[str, torch.Tensor]:
        """Keypoints of a chunk of grey frames (B, 1, h, w) at ``size``: the stateless half, safe in another thread."""
        return self.features(grey)

    def track(self, found: dict[str, torch.Tensor]) -> None:
        """Chain the poses of a chunk described by :meth:`describe`, in frame order."""
        for b in range(found["mask"].shape[0]):
            keep = found["mask"][b]
            keypoints, descriptors = found["keypoints"][b][keep], found["descriptors"][b][keep]
            self.odometry.update(keypoints, descriptors)
            if self.appearance is not None:
                self.appearance.add(keypoints, descriptors)

    def update(self, grey: torch.Tensor) -> None:
        """Track a chunk of consecutive sampled grey frames (B, 1, h, w) at ``size``."""
        self.track(self.describe(grey))

    def poses(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """rotations (M, 3, 3) float32 camera-to-world, centres (M, 3) float32, status (M,) int8."""
        rotations, centers, status = self.odometry.trajectory()
        return rotations.float(), centers.float(), status


def frames_per_chunk(chunk_size: int, height: int, width: int) -> int:
    """``chunk_size``, or fewer frames (at least one) where their RGB would pass :data:`CHUNK_BYTES`."""
    return max(1, min(chunk_size, CHUNK_BYTES // (3 * height * width)))


def _sampled_chunks(source, config: SeeTrekConfig, grey_size: Optional[tuple[int, int]], progress):
    """(indices, RGB, grey) of every ``config.interval``-th frame in chunks of :func:`frames_per_chunk`,
    advancing ``progress`` by source frames; grey is None where ``grey_size`` is (no odometry runs)."""
    size = frames_per_chunk(config.chunk_size, source.info.height, source.info.width)
    if grey_size is None:
        rgb = source.iter_sampled(config.interval, size)
        chunks = ((indices, frames, None) for indices, frames in rgb)
    else:
        chunks = source.iter_sampled_with_grey(config.interval, grey_size, size)
    for chunk_indices, frames, grey in chunks:
        if progress is not None:
            progress.update(int(frames.shape[0]) * config.interval)
        yield chunk_indices, frames, grey


def _described(chunks, tracker: CameraTracker, timer: dict):
    """(indices, frames, keypoints) of each chunk: the feature stage, inline or in a thread of its own.

    Inference mode is entered per chunk, never across a ``yield``: a generator left suspended there (the
    consumer raised) would restore the mode whenever it is collected, in the consumer's thread.
    """
    for chunk_indices, frames, grey in chunks:
        began = time.perf_counter()
        with torch.inference_mode():
            found = tracker.describe(grey)
        timer["features"] += time.perf_counter() - began
        yield chunk_indices, frames, found


def _no_frames(source) -> VideoReadError:
    return VideoReadError(f"{source.info.name}: no frames could be decoded")


def track_camera(source, config: SeeTrekConfig) -> tuple[torch.Tensor, CameraTracker]:
    """Odometry alone over every ``config.interval``-th frame: (M,) frame numbers and the tracker."""
    tracker = CameraTracker(config, source.info.height, source.info.width)
    indices = []
    with torch.inference_mode(), torch_threads(config.odometry_threads):
        for chunk_indices, _, grey in _sampled_chunks(source, config, tracker.size, None):
            tracker.update(grey)
            indices.append(chunk_indices)
    if not indices:
        raise _no_frames(source)
    return torch.cat(indices).long(), tracker


def analyze_source(source, config: SeeTrekConfig, detector, features: BinaryFeatures, progress=None,
                   poses: Optional[PosesInput] = None) -> VideoAnalysis:
    """Detect objects and track the camera over every ``config.interval``-th frame of ``source``.

    Three stages overlap: a reader thread decodes ahead, detector threads run onnxruntime on the
    chunks, and the calling thread runs odometry meanwhile (both release the GIL in their kernels).
    The detector sees every ``config.detection_stride``-th sampled frame; odometry sees them all.
    ``config.detector_threads`` detector calls run at once, each on one core (single-threaded calls on
    consecutive chunks waste none of the time a multi-threaded call loses to its barriers when
    odometry and decoding share the cores); ``config.odometry_threads`` budgets the odometry.

    Args:
        source: an open :class:`~seetrek_torch.video.VideoSource`.
        config: the settings.
        detector: a :class:`~seetrek_torch.semantics.detector.Detector`.
        features: the odometry feature extractor.
        progress: optional tqdm-like bar, advanced by source frames.
        poses: known camera-to-world poses in metres (:func:`~seetrek_torch.geometry.known_poses.sampled_poses`)
            instead of the odometry's path; the odometry then runs only for the points that place objects
            (``config.objects``), and its path is aligned onto the given one (similarity) to carry them over.
    """
    limit_malloc_arenas()  # before the reader and detector threads make their first allocations
    workers = config.detector_threads or available_cores()
    info = source.info
    tracker = CameraTracker(config, info.height, info.width, features)
    indices, detections = [], deque()
    class_sets: list[frozenset] = []
    detection_counts: list[int] = []
    frame_boxes: list[tuple] = []  # (sampled position, xyxy, scores, names) of each frame with boxes
    detected: list[bool] = []
    sampled = trimmed = 0  # sampled frames, and those at the last heap trim
    tracking = poses is None or config.objects
    timer = {"odometry": 0.0, "features": 0.0, "detector": 0.0, "wait_detector": 0.0, "wait_reader": 0.0}

    def collect(pending: tuple) -> None:
        """Boxes, class sets and detection counts of one chunk: its detected frames' from the future, none for the rest."""
        count, first, future = pending
        found = []
        if future is not None:
            waited = time.perf_counter()
            found, seconds = future.result()
            timer["wait_detector"] += time.perf_counter() - waited
            timer["detector"] += seconds
        ran = [False] * count
        ran[first::config.detection_stride] = [True] * len(found)
        results = iter(found)
        for flag in ran:
            xyxy, scores, names = next(results) if flag else (None, None, [])
            if names:
                frame_boxes.append((len(class_sets), xyxy, scores, names))
            class_sets.append(frozenset(names))
            detection_counts.append(len(names))
        detected.extend(ran)

    start = time.perf_counter()
    with (
        torch.inference_mode(),
        torch_threads(config.odometry_threads),
        (progress if progress is not None else nullcontext()),
        ThreadPoolExecutor(workers, thread_name_prefix="seetrek-detect") as detect,
        prefetch(_sampled_chunks(source, config, tracker.size if tracking else None, progress), depth=2) as decoded,
        _feature_stage(_described(decoded, tracker, timer) if tracking else decoded, config.feature_thread) as chunks,
    ):
        while True:
            waited, described = time.perf_counter(), timer["features"]
            chunk = next(chunks, None)
            waited = time.perf_counter() - waited
            # without a feature thread the keypoints were extracted inside next(): that is not waiting
            timer["wait_reader"] += waited if config.feature_thread else waited - (timer["features"] - described)
            if chunk is None:
                break
            chunk_indices, frames, found = chunk
            # the chunk's frames at sampled positions that are multiples of the detection stride
            first = -sampled % config.detection_stride
            picked = frames[first::config.detection_stride]
            future = detect.submit(_timed, detector.labelled, picked) if len(picked) else None
            detections.append((frames.shape[0], first, future))
            sampled += frames.shape[0]
            began = time.perf_counter()
            if tracking:
                tracker.track(found)
            timer["odometry"] += time.perf_counter() - began
            indices.append(chunk_indices)
            if sampled - trimmed >= _TRIM_EVERY:
                release_free_memory()
                trimmed = sampled
            # at most one chunk per detector thread, plus one, waits: that bounds the frames held in memory
            while len(detections) > workers + 1 or (detections and _ready(detections[0])):
                collect(detections.popleft())
        while detections:
            collect(detections.popleft())
    if not indices:
        raise _no_frames(source)
    frame_indices = torch.cat(indices).long()
    frame_times = source.frame_times(frame_indices)
    boxes = Boxes.of_frames(frame_boxes)
    objects = None
    if tracking:
        rotations, centers, status = tracker.poses()
        if config.objects:
            objects = find_objects(boxes, rotations, centers, status != int(StepStatus.HELD), tracker.odometry.points(),
                                   tracker.intrinsics, frame_indices,
                                   (int(info.height), int(info.width)), info.name, tracker.appearance)
    if poses is not None:
        known_rotations, known_centers, known = sampled_poses(poses, frame_indices, frame_times + source.clock_start,
                                                             info.fps, source.info.num_frames,
                                                             source.frame_numbers(frame_indices))
        if objects is not None:
            objects = _onto_known_poses(objects, centers, status, known_centers, known, info.name)
        rotations, centers, status = known_rotations, known_centers, _known_status(known)
    timer["total"] = time.perf_counter() - start
    return VideoAnalysis(
        frame_indices=frame_indices,
        positions=centers,
        rotations=rotations,
        step_status=status,
        class_sets=class_sets,
        fps=float(info.fps),
        num_frames=int(source.info.num_frames),
        size=(int(info.height), int(info.width)),
        intrinsics=tracker.intrinsics,
        detected=torch.tensor(detected, dtype=torch.bool),
        detection_counts=torch.tensor(detection_counts, dtype=torch.long),
        boxes=boxes,
        objects=objects,
        units="relative" if poses is None else "metres",
        frame_times=frame_times,
        timings=timer,
    )


def _known_status(known: torch.Tensor) -> torch.Tensor:
    """Status of given poses: the first known frame FIRST, the other known ones TRACKED, the rest HELD."""
    status = torch.where(known, int(StepStatus.TRACKED), int(StepStatus.HELD)).to(torch.int8)
    status[int(known.nonzero()[0])] = int(StepStatus.FIRST)
    return status


def _onto_known_poses(objects: list, centers: torch.Tensor, status: torch.Tensor, known_centers: torch.Tensor,
                      known: torch.Tensor, name: str) -> list:
    """The objects carried from the odometry's frame onto the given poses' by the similarity that aligns the paths."""
    both = known & (status != int(StepStatus.HELD))
    if int(both.sum()) >= 3:
        scale, rotation, translation = similarity_alignment(centers[both], known_centers[both])
        if scale > 0:
            return moved_objects(objects, scale, rotation, translation)
    warnings.warn(f"{name}: the odometry's path does not move enough to be aligned to the given poses; "
                  "it has no objects", stacklevel=3)
    return []


def _feature_stage(described, in_thread: bool):
    """The described chunks, extracted a chunk ahead in a thread of their own or inline."""
    return prefetch(described, depth=1, name="seetrek-features") if in_thread else nullcontext(described)


def _ready(pending: tuple) -> bool:
    return pending[2] is None or pending[2].done()


def _timed(function, *args):
    began = time.perf_counter()
    return function(*args), time.perf_counter() - began
