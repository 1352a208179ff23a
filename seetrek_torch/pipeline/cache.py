"""On-disk cache of VideoAnalysis, keyed by the video's content and the analysis settings."""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch

from ..config import SeeTrekConfig
from ..errors import InputError, SeeTrekError
from ..runtime.files import write_atomically
from ..video.frame_names import image_sequence, is_frame_sequence
from .results import ANALYSIS_VERSION, SeeTrekResult, VideoAnalysis

__all__ = ["AnalysisCache", "content_hash", "encode_cached", "json_value", "CACHE_VERSION"]

CACHE_VERSION = 4  # 2: frames as shown (display matrix, pixel aspect, HDR tone mapping); 3: the stream players
# show (not a still track), MPEG-TS through PyAV, no frames the decoder drops; 4: image sequences timed by the
# numbers or seconds in their names
_CHUNK = 1 << 20


@lru_cache(maxsize=256)
def _files_hash(paths: tuple[str, ...], stats: tuple[tuple[int, int], ...]) -> str:
    # (size, mtime) of each file are part of the memo key only, so a rewritten file is hashed again
    digest = hashlib.sha256()
    for path in paths:
        if len(paths) > 1:  # the frames of an image sequence: renaming or reordering them changes the video
            digest.update(os.fsencode(os.path.basename(path)) + b"\0")
        with open(path, "rb") as handle:
            while chunk := handle.read(_CHUNK):
                digest.update(chunk)
    return digest.hexdigest()


def content_hash(video: Union[str, os.PathLike, torch.Tensor]) -> str:
    """sha256 hex digest of a video file's bytes (streamed), of an image sequence's names and bytes in frame
    order, or of a frame tensor's shape, dtype and values.

    A file's digest is remembered per (path, size, modification time), an image sequence's per the same of
    each image, so the ~17 questions that VSI-Bench asks about one video read it once.
    """
    if isinstance(video, torch.Tensor):
        digest = hashlib.sha256(f"{tuple(video.shape)} {video.dtype}".encode())
        digest.update(np.ascontiguousarray(video.detach().cpu().numpy()))
        return digest.hexdigest()
    if not isinstance(video, (str, os.PathLike)):
        raise InputError(f"content_hash: expected a path or a tensor, got {type(video).__name__}")
    path = os.path.abspath(os.fspath(video))
    paths = image_sequence(path).files if is_frame_sequence(path) else [path]
    stats = [os.stat(file) for file in paths]
    return _files_hash(tuple(paths), tuple((stat.st_size, stat.st_mtime_ns) for stat in stats))


def json_value(value: Any) -> Any:
    """``default=`` for json.dumps: tensors and numpy arrays as nested lists, numpy numbers as numbers, paths as
    strings (settings such as intrinsics: ``numpy.loadtxt`` of a calibration file)."""
    if isinstance(value, (torch.Tensor, np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot use a {type(value).__name__} in a cache key")


class AnalysisCache:
    """VideoAnalysis entries in ``directory``, one JSON file per (video content, analysis settings).

    The key is the video's :func:`content_hash`, ``config.analysis_key()``, :data:`CACHE_VERSION`
    and the VideoAnalysis format version, so renaming or copying a video keeps its entry, and
    changing a setting that alters the analysis (interval, detector, intrinsics...) does not reuse
    it. Entries are written to a temporary file and renamed into place, so concurrent DataLoader
    workers never read a partial entry (two that analyse the same video at once write equal
    entries; the last rename wins). An entry that cannot be read or does not match its key is
    ignored with a warning and rewritten.

    Attributes:
        directory: where the entries live (created if missing).
        hits: entries read by this process.
        misses: entries that were missing or unusable in this process.
    """

    def __init__(self, directory: Union[str, os.PathLike]) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.misses = 0

    def key(self, video: Union[str, os.PathLike, torch.Tensor], config: SeeTrekConfig) -> dict[str, Any]:
        """Everything an entry depends on, as a JSON-safe dict."""
        key = {
            "cache_version": CACHE_VERSION,
            "analysis_version": ANALYSIS_VERSION,
            "content_sha256": content_hash(video),
            "analysis": config.analysis_key(),
        }
        return json.loads(json.dumps(key, sort_keys=True, default=json_value))

    def path(self, video: Union[str, os.PathLike, torch.Tensor], config: SeeTrekConfig) -> Path:
        """The entry file of ``video`` under ``config``."""
        return self._file(self.key(video, config))

    def _file(self, key: dict[str, Any]) -> Path:
        text = json.dumps(key, sort_keys=True)
        return self.directory / f"{hashlib.sha256(text.encode()).hexdigest()}.json"

    def load(self, video: Union[str, os.PathLike, torch.Tensor], config: SeeTrekConfig) -> Optional[VideoAnalysis]:
        """The cached analysis, or None when there is no usable entry."""
        key = self.key(video, config)
        path = self._file(key)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
            if entry.get("key") != key:
                raise InputError(f"its key {entry.get('key')} is not {key}")
            analysis = VideoAnalysis.from_dict(entry["analysis"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError, SeeTrekError) as error:
            warnings.warn(f"analysis cache entry {path} is unusable and is recomputed: {error}", stacklevel=2)
            self.misses += 1
            return None
        self.hits += 1
        return analysis

    def store(self, video: Union[str, os.PathLike, torch.Tensor], config: SeeTrekConfig, analysis: VideoAnalysis) -> Path:
        """Write ``analysis`` atomically; returns the entry file."""
        key = self.key(video, config)
        path = self._file(key)
        write_atomically(path, json.dumps({"key": key, "analysis": analysis.to_dict()}).encode("utf-8"))
        return path


def encode_cached(seetrek, video: Any, question: Optional[str] = None, bounds: Optional[tuple] = None,
                  cache: Optional[AnalysisCache] = None) -> SeeTrekResult:
    """``seetrek(video, question, bounds)``, taking the analysis from ``cache`` or storing it there.

    Args:
        seetrek: a :class:`~seetrek_torch.SeeTrek`.
        video: a path or a uint8 (T, 3, H, W) tensor.
        question: appended to the prompt.
        bounds: optional ``(start, end)`` in seconds for the keyframes.
        cache: None analyses the video every time.
    """
    if cache is None:
        return seetrek(video, question, bounds)
    with seetrek.open(video) as source:
        analysis = cache.load(video, seetrek.config)
        if analysis is None:
            analysis = seetrek.analyze(source)
            cache.store(video, seetrek.config, analysis)
        return seetrek.encode(source, analysis, question, bounds)
