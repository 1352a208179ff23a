"""One configuration dataclass for the whole pipeline, with the paper's defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

from .errors import ConfigError

__all__ = ["SeeTrekConfig", "SELECTION_METHODS", "PROFILES"]

SELECTION_METHODS = ("balanced", "topk", "temporal", "uniform", "authors")

# Named sets of overrides. "paper": the paper's settings (the defaults). "fast": every 8th frame instead
# of every 4th (for odometry and detection alike), the detector at 320 with one thread, odometry at 400 px
# wide with 400 keypoints, its keypoints extracted in a thread of their own. About 10x faster than the
# authors' tooling on 640x480 video here, at the cost in class sets, keyframes and trajectory accuracy
# (fast camera motion: steps twice as long) that benchmarks/bench_pipeline.py and bench_odometry.py report.
PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "fast": {"interval": 8, "detector_size": 320, "odometry_width": 400, "max_features": 400,
             "detector_threads": 1, "feature_thread": True},
}


@dataclass(frozen=True)
class SeeTrekConfig:
    """Settings of See&Trek. Defaults follow the paper (N=4, K=8, Balanced-TopK, YOLO at 640).

    Attributes:
        interval: sample every ``interval``-th source frame (the paper's N).
        keyframes: number of keyframes to select (the paper's K).
        selection: ``"balanced"`` (Balanced-TopK, eq. 1-2), ``"topk"``, ``"temporal"``
            (Temporal-TopK), ``"uniform"`` or ``"authors"`` (the rule of the authors' released code, not the
            paper's: ranks frames by detections, not classes; see ``selection.authors_balanced_topk``).
        detector: ``"yolo26n"`` (built by ``seetrek build-detector``) or a path to any YOLO ONNX file.
        detector_size: long side of the detector input in pixels.
        confidence: detection score threshold.
        iou: NMS IoU threshold (only for heads that need NMS).
        detection_stride: detect objects on every ``detection_stride``-th sampled frame only (odometry
            still tracks every sampled frame); keyframes are chosen among the detected frames. 1, the
            paper's choice, detects all; 2 halves the detector's time.
        detector_threads: cores given to detection: that many single-threaded onnxruntime calls run
            at once on consecutive chunks; None: every core.
        odometry_threads: torch intra-op threads while analysing (restored after); odometry's
            tensors are small, one thread wastes no time spinning beside the detector's. None: unchanged.
        feature_thread: extract the odometry keypoints in a thread of their own, one chunk ahead of
            the pose tracking. Worth it when detection leaves a core idle (the fast profile); at the
            paper's settings the detector keeps both cores busy and the extra thread only contends.
        intrinsics: camera matrix as a 3x3 nested list or ``(fx, fy, cx, cy)`` at source resolution, of
            the frames as shown (after the display rotation and the sample aspect ratio's stretch);
            ``None`` assumes ``fov_degrees`` of horizontal field of view.
        fov_degrees: assumed horizontal field of view when ``intrinsics`` is None. 60 degrees is
            typical of the phone and RGB-D cameras behind ScanNet and ARKitScenes.
        odometry_width: frames wider than this are downscaled once for odometry (480: 640x480 video is
            tracked at 480x360, 0.56x the pixels for 1.1-1.5x the per-step error of full size).
        max_features: keypoints per frame for odometry (500: ~2 ms a frame less than 700 on one thread,
            the same accuracy over jittered runs since near-planar starts are followed both ways).
        scale: ``"relative"`` scales each odometry step so that triangulated points keep their depth
            from one keyframe pair to the next (the path's shape reflects how far the camera moved);
            ``"unit"`` gives every translated step unit length, as in the paper.
        bev_plane: ``"xz"`` projects onto the ground plane of the first camera (top-down);
            ``"xy"`` reproduces the paper's literal X-Y plot.
        reader: ``"auto"`` or ``"pyav"`` (PyAV), or ``"decord"``.
        frame_rate: frames a second of a tensor, and of images named by frame number (a KITTI-style folder at
            10); None: 30, ScanNet's. Files, and images named by their seconds, carry their own times.
        decoder_threads: FFmpeg threads decoding a file with PyAV, or threads decoding the images of an image
            sequence; None lets FFmpeg choose (images: one per core, at most 8). 1 by
            default: the analysis keeps every core busy anyway, and one decoder thread spends a quarter
            less CPU time than FFmpeg's frame threads (2-minute walk: 1.6 s less wall time).
        chunk_size: sampled frames decoded and processed together, at most: a chunk's RGB stays within 4
            full-HD frames' (~25 MB), so at the default of 8, frames of more than about a megapixel come in
            fewer (1920x1080: 4, 3840x2160: 1), which bounds the analysis's memory (3840x2160: 1.6 GB peak
            in chunks of 8, 1.1 GB in chunks of 1).
        preset: name or path of a preset in ``transforms/`` (prompt sentences and image options).
        show_progress: draw a progress bar over frames.
        objects: beyond the paper: place the detected objects in 3D and merge them into instances
            (``VideoAnalysis.objects``), mark them on the plots and list them in the prompt. Off by default:
            the paper's method.
    """

    interval: int = 4
    keyframes: int = 8
    selection: str = "balanced"
    detector: str = "yolo26n"
    detector_size: int = 640
    confidence: float = 0.25
    iou: float = 0.7
    detection_stride: int = 1
    detector_threads: Optional[int] = None
    odometry_threads: Optional[int] = 1
    feature_thread: bool = False
    intrinsics: Any = None
    fov_degrees: float = 60.0
    odometry_width: int = 480
    max_features: int = 500
    scale: str = "relative"
    bev_plane: str = "xz"
    reader: str = "auto"
    frame_rate: Optional[float] = None
    decoder_threads: Optional[int] = 1
    chunk_size: int = 8
    preset: str = "default"
    show_progress: bool = False
    objects: bool = False

    def __post_init__(self) -> None:
        checks = [
            (isinstance(self.interval, int) and self.interval >= 1, "interval must be an int >= 1"),
            (isinstance(self.keyframes, int) and self.keyframes >= 1, "keyframes must be an int >= 1"),
            (self.selection in SELECTION_METHODS, f"selection must be one of {SELECTION_METHODS}"),
            (isinstance(self.detector_size, int) and self.detector_size >= 32 and self.detector_size % 32 == 0,
             "detector_size must be a multiple of 32, >= 32"),
            (0.0 <= self.confidence <= 1.0, "confidence must lie in [0, 1]"),
            (0.0 < self.iou <= 1.0, "iou must lie in (0, 1]"),
            (isinstance(self.detection_stride, int) and self.detection_stride >= 1,
             "detection_stride must be an int >= 1"),
            (0.0 < self.fov_degrees < 180.0, "fov_degrees must lie in (0, 180)"),
            (self.odometry_width >= 64, "odometry_width must be >= 64"),
            (self.max_features >= 16, "max_features must be >= 16"),
            (self.scale in ("relative", "unit"), "scale must be 'relative' or 'unit'"),
            (self.bev_plane in ("xz", "xy"), "bev_plane must be 'xz' or 'xy'"),
            (self.reader in ("auto", "decord", "pyav"), "reader must be 'auto', 'decord' or 'pyav'"),
            (self.chunk_size >= 1, "chunk_size must be >= 1"),
            (self.frame_rate is None or (isinstance(self.frame_rate, (int, float)) and not isinstance(self.frame_rate, bool)
                                         and 0 < self.frame_rate < float("inf")), "frame_rate must be None or a number > 0"),
            (self.decoder_threads is None or (isinstance(self.decoder_threads, int) and self.decoder_threads >= 1),
             "decoder_threads must be None or an int >= 1"),
            (isinstance(self.feature_thread, bool), "feature_thread must be a bool"),
            (isinstance(self.objects, bool), "objects must be a bool"),
            (self.detector_threads is None or (isinstance(self.detector_threads, int) and self.detector_threads >= 1),
             "detector_threads must be None or an int >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"SeeTrekConfig: {message}")

    @classmethod
    def profile(cls, name: str, **overrides: Any) -> "SeeTrekConfig":
        """The settings of a named profile in :data:`PROFILES`, with ``overrides`` on top."""
        if name not in PROFILES:
            raise ConfigError(f"SeeTrekConfig: unknown profile {name!r}; known: {sorted(PROFILES)}")
        return cls().replace(**{**PROFILES[name], **overrides})

    def replace(self, **overrides: Any) -> "SeeTrekConfig":
        """Return a copy with ``overrides`` applied; unknown names raise ConfigError."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"SeeTrekConfig: unknown option(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    def analysis_key(self) -> dict:
        """The settings that change a VideoAnalysis (for caching): everything but selection/drawing."""
        names = ("interval", "detector", "detector_size", "confidence", "iou", "detection_stride", "intrinsics",
                 "fov_degrees", "odometry_width", "max_features", "scale", "objects", "frame_rate")
        return {name: getattr(self, name) for name in names}
