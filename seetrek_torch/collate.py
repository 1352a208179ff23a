"""DataLoader collation: dataset items -> See&Trek results, or model-ready batches through a processor."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import torch

from .runtime import fork_safety  # noqa: F401  (workers forked after a PyAV read must not inherit its scaler)
from .pipeline.cache import AnalysisCache, encode_cached
from .errors import ConfigError, DetectorError, InputError, ItemError
from .pipeline.module import SeeTrek
from .encoding.resize import fit_long_side
from .video import open_video
from .runtime.threads import available_cores

__all__ = ["SeeTrekCollator", "ResultBatch", "BatchInfo", "SkippedItem", "UniformFrames", "uniform_frames", "ON_ERROR"]

ON_ERROR = ("raise", "skip", "uniform")
# errors of the set-up rather than of one item: every item would fail the same way, so no policy applies
_SETUP_ERRORS = (ConfigError, DetectorError)


@dataclass
class SkippedItem:
    """An item left out of a batch by ``on_error="skip"``.

    Attributes:
        index: position of the item in the list handed to the collator.
        name: the item's ``id``, else its video file name.
        error: the error message.
    """

    index: int
    name: str
    error: str


@dataclass
class BatchInfo:
    """What a batch holds besides model inputs, one entry per kept item (in batch order) unless noted.

    Attributes:
        names: item names (``id``, else the video file name).
        questions: the questions.
        answers: the answers, None where an item has none.
        fallbacks: batch positions of the items encoded by the ``"uniform"`` fallback.
        skipped: the items dropped by ``on_error="skip"``.
    """

    names: list = field(default_factory=list)
    questions: list = field(default_factory=list)
    answers: list = field(default_factory=list)
    fallbacks: list = field(default_factory=list)
    skipped: list = field(default_factory=list)


class ResultBatch(list):
    """The collator's output without a processor: a list of SeeTrekResult (or UniformFrames) with ``info``."""

    def __init__(self, results: Sequence[Any], info: BatchInfo) -> None:
        super().__init__(results)
        self.info = info


@dataclass
class UniformFrames:
    """The ``"uniform"`` fallback for an item See&Trek failed on: plain frames, no markers, plots or points.

    Attributes:
        keyframes: (K, 3, H, W) uint8 frames sampled uniformly over the video (or its bounds).
        keyframe_indices: (K,) long source frame numbers.
        prompt: the question alone (there is no spatial information to describe).
        error: why See&Trek failed.
        fps: frames per second of the source (its mean rate).
        num_frames: frame count of the source.
        keyframe_times: (K,) float64 seconds at which the frames are shown
            (:meth:`~seetrek_torch.video.VideoSource.frame_times`).
    """

    keyframes: torch.Tensor
    keyframe_indices: torch.Tensor
    prompt: str
    error: str
    fps: float
    num_frames: int
    keyframe_times: torch.Tensor

    def images(self) -> list[torch.Tensor]:
        """The K frames, each (3, H, W) uint8 (the model order of SeeTrekResult.images, without plots)."""
        return list(self.keyframes.unbind(0))


def uniform_frames(video: Any, keyframes: int, question: str, error: str = "", bounds: Optional[tuple] = None,
                   reader: str = "auto", frame_size: Optional[int] = None, fps: Optional[float] = None) -> UniformFrames:
    """K frames evenly spaced over the video, or over ``bounds`` (seconds), downscaled to ``frame_size``;
    ``fps``: of a tensor or of images named by frame number (:func:`~seetrek_torch.video.open_video`)."""
    with open_video(video, reader=reader, fps=fps) as source:
        info = source.info
        first, last = 0, info.num_frames - 1
        if bounds is not None:
            times = source.frame_times(torch.arange(info.num_frames))
            first = int(torch.searchsorted(times, float(bounds[0])))
            last = int(torch.searchsorted(times, float(bounds[1]), right=True)) - 1
        if last < first:
            raise InputError(f"{info.name}: bounds {tuple(bounds)} hold no frame of the video")
        indices = torch.linspace(first, last, keyframes).round().long().unique()
        frames = source.read(indices.tolist())
        times = source.frame_times(indices)
    return UniformFrames(fit_long_side(frames, frame_size), indices, question, error, info.fps, info.num_frames,
                         times)


def _item_name(item: Any, index: int) -> str:
    if isinstance(item, dict):
        if item.get("id") is not None:
            return str(item["id"])
        video = item.get("video")
        if isinstance(video, (str, os.PathLike)):
            return os.path.basename(os.fspath(video))
        if isinstance(video, torch.Tensor):
            return "tensor"
    return f"#{index}"


def _check_item(item: Any) -> None:
    if not isinstance(item, dict):
        raise InputError(f"an item must be a dict with 'video' and 'question', got {type(item).__name__}")
    if not isinstance(item.get("video"), (str, os.PathLike, torch.Tensor)):
        raise InputError(f"'video' must be a path or a uint8 (T, 3, H, W) tensor, got {type(item.get('video')).__name__}")
    if not isinstance(item.get("question"), str):
        raise InputError(f"'question' must be a str, got {type(item.get('question')).__name__}")
    bounds = item.get("bounds")
    if bounds is not None and not (isinstance(bounds, (tuple, list)) and len(bounds) == 2):
        raise InputError(f"'bounds' must be (start, end) in seconds, got {bounds!r}")


class SeeTrekCollator:
    """``collate_fn`` for a DataLoader over items ``{"video", "question", "answer"?, "bounds"?, "id"?}``.

    ``video`` is a path or a uint8 (T, 3, H, W) tensor, ``bounds`` an optional ``(start, end)`` in
    seconds; other keys are ignored. Without a processor a batch is a :class:`ResultBatch` (a list of
    SeeTrekResult); with one it is a ``seetrek_torch.hf.SeeTrekBatch``, a transformers ``BatchFeature``
    of model inputs. Either way ``batch.info`` (:class:`BatchInfo`) names the items, keeps the
    answers and records the skipped ones; it travels with the batch out of DataLoader workers.

    In a DataLoader worker the collator first builds its own SeeTrek whose onnxruntime session (created
    there, on first use) runs ``worker_threads`` threads (default: the available cores split evenly
    among the workers, at least one); torch keeps the single thread DataLoader gives each worker. So
    N workers on N cores do not oversubscribe them.

    Args:
        seetrek: the :class:`~seetrek_torch.SeeTrek` that encodes the items.
        processor: None; a transformers processor, wrapped as ``SeeTrekProcessor(processor, seetrek)``;
            or a ``SeeTrekProcessor`` (then ``seetrek`` may be None and the processor's is used).
        on_error: what an item that fails to encode does; errors of the set-up (ConfigError,
            DetectorError) always propagate.

            - ``"raise"``: raise :class:`~seetrek_torch.ItemError` naming the item.
            - ``"skip"``: drop the item, record it in ``batch.info.skipped`` and warn; a batch whose
              items all failed is empty.
            - ``"uniform"``: replace it by :class:`UniformFrames` (K frames evenly spaced over the
              video or its bounds, no markers or plots, the question alone as text) and list it in
              ``batch.info.fallbacks``; when even those frames cannot be read (a missing or corrupt
              file) raise ItemError, as ``"raise"`` does.
        cache_dir: keep each video's analysis in an :class:`~seetrek_torch.pipeline.cache.AnalysisCache`
            there, so the other questions about a video only select, draw and plot.
        labels: with a processor and answers: True appends each answer as the assistant turn and
            returns ``labels`` (the answer tokens, -100 elsewhere); False leaves the prompts open for
            ``generate()``. Either all items of a batch have answers or none.
        worker_threads: onnxruntime threads per DataLoader worker; None splits the cores among the workers.
    """

    def __init__(self, seetrek: Optional[SeeTrek], processor: Any = None, on_error: str = "raise",
                 cache_dir: Optional[str | os.PathLike] = None, labels: bool = True,
                 worker_threads: Optional[int] = None) -> None:
        if on_error not in ON_ERROR:
            raise ConfigError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        if worker_threads is not None and (not isinstance(worker_threads, int) or worker_threads < 1):
            raise ConfigError(f"worker_threads must be None or an int >= 1, got {worker_threads!r}")
        if processor is not None:
            from .hf.processor import SeeTrekProcessor  # transformers is needed only with a processor

            if not isinstance(processor, SeeTrekProcessor):
                processor = SeeTrekProcessor(processor, seetrek=seetrek)
            elif seetrek is not None and seetrek is not processor.seetrek:
                raise ConfigError("pass seetrek=None with a SeeTrekProcessor, or the same SeeTrek it wraps")
            seetrek = processor.seetrek
        if not isinstance(seetrek, SeeTrek):
            raise ConfigError(f"seetrek must be a SeeTrek module, got {type(seetrek).__name__}")
        self.seetrek, self.processor, self.on_error = seetrek, processor, on_error
        self.cache = AnalysisCache(cache_dir) if cache_dir is not None else None
        self.labels, self.worker_threads = labels, worker_threads
        self._pid = os.getpid()

    def _enter_worker(self) -> None:
        """Once per DataLoader worker process: give it its own detector with its share of the cores."""
        info = torch.utils.data.get_worker_info()
        if info is None or self._pid == os.getpid():
            return
        self._pid = os.getpid()
        threads = self.worker_threads or max(1, available_cores() // info.num_workers)
        # torch keeps the one thread DataLoader gives each worker: more OpenMP threads in a child forked
        # from a process that has run parallel ops deadlock in libgomp. A session inherited through fork
        # has lost its thread pool, so a fresh module opens its own.
        self.seetrek = type(self.seetrek)(self.seetrek.config.replace(detector_threads=threads))

    def _encode(self, item: dict, index: int, name: str, info: BatchInfo) -> Any:
        c = self.seetrek.config
        try:
            _check_item(item)
            return encode_cached(self.seetrek, item["video"], item["question"], item.get("bounds"), self.cache)
        except _SETUP_ERRORS:
            raise
        except Exception as error:
            if self.on_error == "raise":
                raise ItemError(f"item {index} ({name}): {error}", index, name) from error
            if self.on_error == "skip":
                warnings.warn(f"skipping item {index} ({name}): {error}", stacklevel=3)
                info.skipped.append(SkippedItem(index, name, str(error)))
                return None
            try:
                fallback = uniform_frames(item["video"], c.keyframes, item["question"], str(error), item.get("bounds"),
                                          c.reader, self.seetrek.preset.get("frame_size"), c.frame_rate)
            except Exception as read_error:
                raise ItemError(f"item {index} ({name}): {error}; the uniform fallback cannot read frames "
                                f"either: {read_error}", index, name) from read_error
            warnings.warn(f"item {index} ({name}): See&Trek failed ({error}); using {len(fallback.keyframes)} "
                          "uniformly sampled frames", stacklevel=3)
            return fallback

    def __call__(self, items: Sequence[dict]) -> Any:
        self._enter_worker()
        info, results = BatchInfo(), []
        for index, item in enumerate(items):
            name = _item_name(item, index)
            result = self._encode(item, index, name, info)
            if result is None:
                continue
            if isinstance(result, UniformFrames):
                info.fallbacks.append(len(results))
            results.append(result)
            info.names.append(name)
            info.questions.append(item["question"])
            info.answers.append(item.get("answer"))
        if self.processor is None:
            return ResultBatch(results, info)
        return self.processor.collate(results, info, self.labels)
