"""Dataset preprocessing: a manifest of videos -> one VideoAnalysis record per video, on a process pool or Ray."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence, Union

from ..config import SeeTrekConfig
from ..errors import ConfigError
from ..pipeline.module import SeeTrek
from ..runtime.files import write_atomically
from ..runtime.threads import available_cores
from ..video import decode_timeout
from .local_engine import run_local
from .manifest import iter_manifest
from .progress import Progress
from .ray_engine import run_ray
from .records import open_store, record_key
from .work_queue import WorkQueue

__all__ = ["preprocess", "BatchSummary", "ENGINES"]

ENGINES = ("local", "ray")


@dataclass
class BatchSummary:
    """What one :func:`preprocess` run did.

    Attributes:
        total: items in the manifest.
        done_before: items an earlier run had recorded, not processed again.
        ok: items processed successfully by this run.
        failed: item key -> error, for the items that failed in this run (the video's own error).
        lost: item key -> why, for the items whose worker was lost every time this run tried them (a
            process, actor or node gone): recorded as ``"lost"``, which the next run tries again.
        retried: items tried again in this run after their worker was lost.
        seconds: wall time of this run, worker start-up included.
        scan_seconds: of those, the time to check the manifest and read the records, before any worker.
        engine: ``"local"`` or ``"ray"``.
        workers: worker processes (local) or actors (Ray).
        by_worker: videos each local worker (``"worker N"``) or each Ray node (``"node <id>"``) processed.
        out_dir: where the records are.
    """

    total: int
    done_before: int
    ok: int = 0
    failed: dict = field(default_factory=dict)
    lost: dict = field(default_factory=dict)
    retried: int = 0
    seconds: float = 0.0
    scan_seconds: float = 0.0
    engine: str = "local"
    workers: int = 1
    by_worker: dict = field(default_factory=dict)
    out_dir: str = ""

    @property
    def processed(self) -> int:
        """Items this run recorded (ok, failed or lost)."""
        return self.ok + len(self.failed) + len(self.lost)

    @property
    def videos_per_second(self) -> float:
        return self.processed / self.seconds if self.seconds > 0 else 0.0

    def __str__(self) -> str:
        text = (f"{self.processed} video(s) processed in {self.seconds:.1f} s ({self.videos_per_second:.2f}/s, "
                f"{self.engine}, {self.workers} worker(s)): {self.ok} ok, {len(self.failed)} failed, "
                f"{len(self.lost)} lost, {self.retried} retried after a lost worker; {self.done_before} done "
                f"before; records in {self.out_dir}")
        if self.by_worker and self.seconds > 0:
            text += "\nper " + ("node" if self.engine == "ray" else "worker") + ": " + ", ".join(
                f"{name} {count} ({count / self.seconds:.2f}/s)" for name, count in sorted(self.by_worker.items()))
        return text


def _wanted(outcome: Optional[str], retry_errors: bool) -> bool:
    """Whether an item recorded with ``outcome`` (None: not recorded) is to be processed: a lost one always."""
    return outcome not in (("ok",) if retry_errors else ("ok", "error"))


def preprocess(
    manifest: Union[str, os.PathLike, Sequence],
    out_dir: Union[str, os.PathLike],
    engine: str = "local",
    workers: int = 1,
    threads: Optional[int] = None,
    config: Optional[SeeTrekConfig] = None,
    images: bool = False,
    cache_dir: Optional[Union[str, os.PathLike]] = None,
    format: str = "jsonl",
    retry_errors: bool = False,
    ray_address: Optional[str] = None,
    progress: bool = False,
    **overrides: Any,
) -> BatchSummary:
    """Analyse every video of ``manifest`` and write one record per video under ``out_dir``.

    Resumable: items already recorded are skipped (failed ones too, unless ``retry_errors``; lost ones never).
    A failing item or a stalled decoder (see :func:`~seetrek_torch.video.decode_timeout`) gives an error
    record and the run goes on. An item whose worker is lost (a process killed, a Ray actor or node gone) is
    given to another worker, up to 3 tries, then recorded as ``"lost"``. Records are written by this process
    only, atomically (JSONL: whole fsynced lines; Parquet: whole part files), so a run killed at any point
    leaves complete records. The manifest and the records are streamed: the driver holds the items' keys,
    not the items nor the analyses.

    Args:
        manifest: see :func:`read_manifest`.
        out_dir: ``records.jsonl`` or ``records/*.parquet``, ``images/`` and ``summary.json`` go here.
        engine: ``"local"`` (worker processes on this machine) or ``"ray"`` (an actor pool; connects to
            ``ray_address`` (``"auto"``: the cluster running on this machine), else to ``$RAY_ADDRESS``, else
            starts a Ray of its own on loopback (:func:`start_local_ray`) for the run; a Ray session the caller
            opened is used as it is).
        workers: worker processes or actors, each with its own SeeTrek and onnxruntime session.
        threads: torch and onnxruntime threads per worker (CPUs per actor); None divides the cores (local) or
            the cluster's CPUs (Ray) among the workers.
        config: the settings (default SeeTrekConfig()), with ``overrides`` applied.
        images: also write the K + 2 images of each video (keyframes with markers, BEV, 3D) as PNG.
        cache_dir: share analyses with an :class:`~seetrek_torch.pipeline.cache.AnalysisCache` there (for instance
            the one a SeeTrekCollator will read).
        format: ``"jsonl"`` or ``"parquet"`` (``analysis`` as JSON text).
        retry_errors: process items recorded as failed again.
        ray_address: for engine="ray" when Ray is not initialised yet, e.g. ``"ray://head:10001"``.
        progress: show done / failed / lost, the rate and the ETA on stderr as the run goes.

    Returns:
        the :class:`BatchSummary`, also written to ``out_dir/summary.json``.

    Raises:
        InputError, ConfigError: a malformed manifest or option; DetectorError: no detector. Nothing about one
        video is raised.
    """
    if engine not in ENGINES:
        raise ConfigError(f"engine must be one of {ENGINES}, got {engine!r}")
    for value, name in ((workers, "workers"), (threads, "threads")):
        if value is not None and not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise ConfigError(f"{name} must be an int >= 1, got {value!r}")
    config = (config or SeeTrekConfig()).replace(**overrides)
    SeeTrek(config)  # a bad preset or a missing detector fails here, not in every worker
    start = time.perf_counter()
    keys = [item["key"] for item in iter_manifest(manifest)]  # the whole manifest is checked before any work
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = open_store(out, format)
    try:
        done = store.resume()
        todo = sum(_wanted(done.get(key), retry_errors) for key in keys)
        summary = BatchSummary(total=len(keys), done_before=len(keys) - todo, engine=engine, workers=workers,
                               out_dir=str(out))
        del keys
        queue = WorkQueue((item for item in iter_manifest(manifest) if _wanted(done.get(item["key"]), retry_errors)),
                          todo)
        summary.scan_seconds = round(time.perf_counter() - start, 3)
        if todo:
            if threads is None and engine == "local":
                threads = max(1, available_cores() // workers)
            worker_args = {"config": config, "out_dir": str(out), "images": images, "threads": threads,
                           "cache_dir": None if cache_dir is None else os.fspath(cache_dir),
                           "decode_timeout": decode_timeout()}
            records = (run_local(queue, worker_args, min(workers, todo)) if engine == "local"
                       else run_ray(queue, worker_args, min(workers, todo), ray_address))
            _collect(records, store, summary, Progress(summary.total, summary.done_before, enabled=progress))
            summary.retried = queue.retried
    finally:
        store.close()
    summary.seconds = round(time.perf_counter() - start, 3)
    write_atomically(out / "summary.json", json.dumps(asdict(summary), indent=1).encode())
    return summary


def _collect(records: Iterator[tuple[dict, str]], store, summary: BatchSummary, progress: Progress) -> None:
    """Store each record as it arrives, count it in ``summary`` and show the progress."""
    for record, worker in records:
        store.append(record)
        key = record_key(record)
        if record["status"] == "ok":
            summary.ok += 1
        else:
            (summary.lost if record["status"] == "lost" else summary.failed)[key] = record["error"]
        summary.by_worker[worker] = summary.by_worker.get(worker, 0) + 1
        progress.update(summary.processed, len(summary.failed), len(summary.lost))
    progress.update(summary.processed, len(summary.failed), len(summary.lost), final=True)
