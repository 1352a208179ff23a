"""The See&Trek transform as an ``nn.Module``: video -> VideoAnalysis -> SeeTrekResult."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Any, Iterator, Optional

import torch

from .analysis import analyze_source
from ..encoding.colors import trajectory_colors
from ..config import SeeTrekConfig
from ..runtime.cpu import kernel_mode
from ..semantics.detector import Detector
from ..encoding.markers import draw_markers
from ..errors import InputError
from ..geometry.known_poses import PosesInput
from ..geometry.features import BinaryFeatures
from ..encoding.plots import render_bev, render_trajectory_3d
from ..encoding.presets import load_preset
from ..encoding.prompt import analysis_prompt, normalized_points
from ..encoding.resize import fit_long_side
from .results import SeeTrekResult, VideoAnalysis
from ..semantics.selection import select_keyframes, valid_mask
from ..video import VideoSource, open_video

__all__ = ["SeeTrek", "analyze_video"]


class SeeTrek(torch.nn.Module):
    """Training-free spatial prompting of a video (See&Trek).

    ``SeeTrek(config=None, **overrides)``; ``forward(video, question=None, bounds=None)`` returns a
    :class:`SeeTrekResult`. ``video`` is a path or a uint8 RGB tensor (T, 3, H, W); ``bounds`` an
    optional ``(start, end)`` in seconds restricting the keyframes.

    The detector session is created on first use, so the module can be sent to DataLoader workers.
    """

    def __init__(self, config: Optional[SeeTrekConfig] = None, **overrides: Any) -> None:
        super().__init__()
        config = config or SeeTrekConfig()
        self.config = config.replace(**overrides) if overrides else config
        c = self.config
        kernel_mode()  # a bad $SEETREK_CPU_KERNELS fails here, not in the middle of an analysis
        self.preset = load_preset(c.preset)
        self.features = BinaryFeatures(max_keypoints=c.max_features)
        self.detector = Detector(
            c.detector, size=c.detector_size, confidence=c.confidence, iou=c.iou, threads=1
        )  # single-threaded calls, config.detector_threads of them at once (see analyze_source)

    def open(self, video: Any) -> VideoSource:
        """Open a path or wrap a (T, 3, H, W) uint8 tensor with this configuration's reader, frame rate and decoder
        threads."""
        c = self.config
        return open_video(video, reader=c.reader, fps=c.frame_rate, decoder_threads=c.decoder_threads)

    @contextmanager
    def _opened(self, video: Any) -> Iterator[VideoSource]:
        source = video if isinstance(video, VideoSource) else self.open(video)
        try:
            yield source
        finally:
            if source is not video:
                source.close()

    def _progress(self, source: VideoSource):
        if not self.config.show_progress:
            return None
        from tqdm import tqdm

        return tqdm(total=source.info.num_frames, unit="frame", desc=source.info.name, leave=False)

    def analyze(self, video: Any, poses: Optional[PosesInput] = None) -> VideoAnalysis:
        """The question-independent analysis of ``video`` (cacheable, see VideoAnalysis.to_dict).

        Args:
            video: a path or a uint8 (T, 3, H, W) tensor.
            poses: known camera-to-world poses in metres instead of the odometry's path: a TUM file
                (timestamps in seconds from the video's start), a (T, 4, 4) tensor per source frame, or a
                folder of per-frame 4x4 text files (ScanNet's ``pose/``); see
                :func:`~seetrek_torch.geometry.known_poses.sampled_poses`. The analysis is then in metres.
        """
        with self._opened(video) as source:
            return analyze_source(source, self.config, self.detector, self.features, self._progress(source), poses)

    def encode(
        self, video: Any, analysis: VideoAnalysis, question: Optional[str] = None, bounds: Optional[tuple] = None
    ) -> SeeTrekResult:
        """Select keyframes, draw their markers, plot the trajectory and write the prompt."""
        if not isinstance(analysis, VideoAnalysis):
            raise InputError(f"analysis must be a VideoAnalysis, got {type(analysis).__name__}")
        c = self.config
        valid = valid_mask(analysis.frame_times, bounds, analysis.step_ok) & analysis.detected
        chosen = select_keyframes(analysis.class_sets, c.keyframes, c.selection, valid, analysis.detection_counts)
        frame_numbers = analysis.frame_indices[chosen]
        with self._opened(video) as source:
            if tuple(source.info.size) != tuple(analysis.size):
                raise InputError(
                    f"{source.info.name}: frames are {source.info.size}, the analysis was made on {analysis.size}"
                )
            frames = source.read(frame_numbers.tolist())
        colors = trajectory_colors(chosen, len(analysis))
        radius = self.preset.get("marker", {}).get("radius_fraction", 0.07)
        keyframes = draw_markers(fit_long_side(frames, self.preset.get("frame_size")), frame_numbers.tolist(), colors, radius)
        size = tuple(self.preset.get("plot_size") or keyframes.shape[-2:])
        all_numbers = analysis.frame_indices.tolist()
        points = normalized_points(analysis.positions, chosen, analysis.units)
        objects = analysis.objects or ()
        return SeeTrekResult(
            keyframes=keyframes,
            keyframe_indices=frame_numbers,
            bev=render_bev(analysis.positions, all_numbers, chosen, size, c.bev_plane, objects),
            trajectory_3d=render_trajectory_3d(analysis.positions, all_numbers, chosen, size, objects),
            points=points,
            prompt=analysis_prompt(analysis, points, frame_numbers.tolist(), question, self.preset),
            analysis=analysis,
        )

    def forward(self, video: Any, question: Optional[str] = None, bounds: Optional[tuple] = None,
                poses: Optional[PosesInput] = None) -> SeeTrekResult:
        with self._opened(video) as source:
            # analyze(source) alone without poses: an override of analyze(video) keeps working
            analysis = self.analyze(source) if poses is None else self.analyze(source, poses=poses)
            return self.encode(source, analysis, question, bounds)


def analyze_video(video: Any, interval: int = 4, intrinsics: Any = None, **overrides: Any) -> VideoAnalysis:
    """Functional twin of :meth:`SeeTrek.analyze`: ``overrides`` are SeeTrekConfig fields."""
    return SeeTrek(interval=interval, intrinsics=intrinsics, **overrides).analyze(video)
