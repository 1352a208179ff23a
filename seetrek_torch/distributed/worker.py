"""The work on one video in a worker: its analysis, images and record, with one SeeTrek (one onnxruntime session)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
import warnings
from pathlib import Path
from typing import Any, Optional

import torch

from ..config import SeeTrekConfig
from ..encoding.png import encode_png
from ..errors import SeeTrekError
from ..pipeline.analysis import analyze_source
from ..pipeline.cache import AnalysisCache
from ..pipeline.module import SeeTrek
from ..runtime.files import write_atomically
from ..semantics.selection import valid_mask
from ..video import DECODE_TIMEOUT_ENV, stalled_decoders

__all__ = ["VideoWorker", "serve", "lost_record", "error_record"]


def _safe_name(key: str) -> str:
    """A folder name for an item: its file stem, made safe, and a hash of its key (stems repeat across folders)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(key).stem)[:60] or "video"
    return f"{stem}-{hashlib.sha1(key.encode()).hexdigest()[:10]}"


class VideoWorker:
    """Processes manifest items one at a time with one SeeTrek, i.e. one onnxruntime session.

    Args:
        config: the settings; an item's ``intrinsics`` replace ``config.intrinsics`` for that item.
        out_dir: where the images go (``images/<name>/``).
        images: also render and write the K + 2 images.
        cache_dir: read and store each analysis in an AnalysisCache there.
        threads: torch and onnxruntime threads of this worker.
        decode_timeout: the driver's decode watchdog limit (None: off); Ray workers and forked
            workers do not see the driver's environment.
    """

    def __init__(self, config: SeeTrekConfig, out_dir: str, images: bool, cache_dir: Optional[str],
                 threads: int, decode_timeout: Optional[float]) -> None:
        os.environ[DECODE_TIMEOUT_ENV] = str(decode_timeout or 0)
        torch.set_num_threads(threads)
        self.seetrek = SeeTrek(config.replace(detector_threads=threads))
        self.out_dir, self.images = Path(out_dir), images
        self.cache = AnalysisCache(cache_dir) if cache_dir is not None else None

    def __call__(self, item: dict) -> dict:
        """The record of one item; every failure becomes an error record, so the run goes on."""
        start = time.perf_counter()
        record = {key: item[key] for key in ("video", "id") if key in item}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                out = self._process(item)
                json.dumps(out, allow_nan=False)  # a record that cannot be stored must not stop the run
                record.update(status="ok", **out)
            except Exception as error:  # the type is named: a non-SeeTrekError is a bug worth reporting
                record.update(status="error", error=f"{type(error).__name__}: {error}")
        if caught:
            record["warnings"] = sorted({str(warning.message) for warning in caught})
        record["seconds"] = round(time.perf_counter() - start, 3)
        return record

    def _process(self, item: dict) -> dict:
        config = self.seetrek.config
        if "intrinsics" in item:
            config = config.replace(intrinsics=item["intrinsics"])
        bounds = item.get("bounds")
        out: dict[str, Any] = {}
        with self.seetrek.open(item["path"]) as source:  # reader and decoder threads: not item-specific
            analysis = self.cache.load(item["path"], config) if self.cache is not None else None
            if analysis is None:
                analysis = analyze_source(source, config, self.seetrek.detector, self.seetrek.features)
                if not (torch.isfinite(analysis.positions).all() and torch.isfinite(analysis.rotations).all()):
                    raise SeeTrekError(f"{source.info.name}: the odometry produced non-finite poses")
                if self.cache is not None:
                    self.cache.store(item["path"], config, analysis)
            valid_mask(analysis.frame_times, bounds, analysis.step_ok)  # a bad bounds entry fails here
            out["analysis"] = analysis.to_dict()
            if self.images:
                out["images"] = self._write_images(item["key"], self.seetrek.encode(source, analysis, bounds=bounds))
        return out

    def _write_images(self, key: str, result) -> list[str]:
        folder = self.out_dir / "images" / _safe_name(key)
        folder.mkdir(parents=True, exist_ok=True)
        numbers = result.keyframe_indices.tolist()
        names = [f"keyframe_{i:02d}_frame{n:06d}.png" for i, n in enumerate(numbers)] + ["bev.png", "trajectory_3d.png"]
        for name, image in zip(names, result.images()):
            write_atomically(folder / name, encode_png(image))
        return [str((folder / name).relative_to(self.out_dir)) for name in names]


def serve(connection, worker_args: dict) -> None:
    """A local worker process: items in, records out, until told to stop."""
    try:
        worker = VideoWorker(**worker_args)
    except Exception as error:
        connection.send({"setup_error": f"{type(error).__name__}: {error}"})
        return
    connection.send({"ready": True})
    try:
        while (item := connection.recv()) is not None:
            connection.send(worker(item))
            if stalled_decoders():
                # an abandoned decoder thread keeps its core until the process ends: make room for a fresh worker
                connection.close()
                os._exit(0)
    except (EOFError, OSError):
        pass  # the driver has gone


def error_record(item: dict, error: str, status: str = "error") -> dict:
    """The record of an item that failed without an analysis: ``error`` is ``"Type: message"``."""
    return {**{key: item[key] for key in ("video", "id") if key in item}, "status": status, "error": error,
            "seconds": 0.0}


def lost_record(item: dict, why: str) -> dict:
    """The record of an item the infrastructure lost (status ``"lost"``: a rerun tries it again)."""
    return error_record(item, f"WorkerLost: {why}", status="lost")
