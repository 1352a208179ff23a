"""Dataset preprocessing: a manifest of videos -> one VideoAnalysis record per video, on a process pool or Ray Data."""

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
from .manifest import read_manifest
from .ray_engine import run_ray
from .records import open_store, record_key
from .worker import lost_record

__all__ = ["preprocess", "BatchSummary", "ENGINES"]

ENGINES = ("local", "ray")


@dataclass
class BatchSummary:
    """What one :func:`preprocess` run did.

    Attributes:
        total: items in the manifest.
        done_before: items an earlier run had recorded, not processed again.
        ok: items processed successfully by this run.
        failed: item key -> error, for the items that failed in this run.
        seconds: wall time of this run, worker start-up included.
        engine: ``"local"`` or ``"ray"``.
        workers: worker processes (local) or actors (Ray).
        out_dir: where the records are.
    """

    total: int
    done_before: int
    ok: int
    failed: dict = field(default_factory=dict)
    seconds: float = 0.0
    engine: str = "local"
    workers: int = 1
    out_dir: str = ""

    @property
    def processed(self) -> int:
        """Items this run processed (ok or failed)."""
        return self.ok + len(self.failed)

    @property
    def videos_per_second(self) -> float:
        return self.processed / self.seconds if self.seconds > 0 else 0.0

    def __str__(self) -> str:
        return (f"{self.processed} video(s) processed in {self.seconds:.1f} s ({self.videos_per_second:.2f}/s, "
                f"{self.engine}, {self.workers} worker(s)): {self.ok} ok, {len(self.failed)} failed; "
                f"{self.done_before} done before; records in {self.out_dir}")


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

    Resumable: items already recorded are skipped (failed ones too, unless ``retry_errors``). A failing
    item, a stalled decoder (see :func:`~seetrek_torch.video.decode_timeout`) or a dead worker gives an
    error record and the run goes on. Records are written by this process only, atomically (JSONL: whole
    fsynced lines; Parquet: whole part files), so a run killed at any point leaves complete records.

    Args:
        manifest: see :func:`read_manifest`.
        out_dir: ``records.jsonl`` or ``records/*.parquet``, ``images/`` and ``summary.json`` go here.
        engine: ``"local"`` (worker processes on this machine) or ``"ray"`` (Ray Data ``map_batches`` over an
            actor pool; connects to ``ray_address`` (``"auto"``: the cluster running on this machine), else to
            ``$RAY_ADDRESS``, else starts a Ray of its own on loopback (:func:`start_local_ray`) for the run; a
            Ray session the caller opened is used as it is).
        workers: worker processes or actors, each with its own SeeTrek and onnxruntime session.
        threads: torch and onnxruntime threads per worker; None divides the cores (local) or the cluster's
            CPUs (Ray) among the workers.
        config: the settings (default SeeTrekConfig()), with ``overrides`` applied.
        images: also write the K + 2 images of each video (keyframes with markers, BEV, 3D) as PNG.
        cache_dir: share analyses with an :class:`~seetrek_torch.pipeline.cache.AnalysisCache` there (for instance
            the one a SeeTrekCollator will read).
        format: ``"jsonl"`` or ``"parquet"`` (``analysis`` as JSON text).
        retry_errors: process items recorded as failed again.
        ray_address: for engine="ray" when Ray is not initialised yet, e.g. ``"ray://head:10001"``.
        progress: show a progress bar over videos.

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
    items = read_manifest(manifest)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    store = open_store(out, format)
    try:
        done = {record_key(record): record["status"] for record in store.resume()}
        skip = ("ok",) if retry_errors else ("ok", "error")
        todo = [item for item in items if done.get(item["key"]) not in skip]
        summary = BatchSummary(total=len(items), done_before=len(items) - len(todo), ok=0, engine=engine,
                               workers=workers, out_dir=str(out))
        if todo:
            if threads is None and engine == "local":
                threads = max(1, available_cores() // workers)
            worker_args = {"config": config, "out_dir": str(out), "images": images, "threads": threads,
                           "cache_dir": None if cache_dir is None else os.fspath(cache_dir),
                           "decode_timeout": decode_timeout()}
            records = (run_local(todo, worker_args, workers) if engine == "local"
                       else run_ray(todo, worker_args, workers, ray_address))
            _collect(records, todo, store, summary, progress)
    finally:
        store.close()
    summary.seconds = round(time.perf_counter() - start, 3)
    write_atomically(out / "summary.json", json.dumps(asdict(summary), indent=1).encode())
    return summary


def _collect(records: Iterator[dict], todo: list[dict], store, summary: BatchSummary, progress: bool) -> None:
    """Store each record as it arrives; items the engine never returned (Ray gave up on them) are recorded lost."""
    from tqdm import tqdm

    waiting = {item["key"]: item for item in todo}
    with tqdm(total=len(todo), unit="video", disable=not progress, desc="seetrek batch") as bar:
        for record in records:
            _store(store, record, waiting, summary)
            bar.update(1)
            bar.set_postfix(failed=len(summary.failed))
        for item in list(waiting.values()):
            _store(store, lost_record(item, "no result came back from its worker, which died repeatedly"), waiting,
                   summary)
            bar.update(1)


def _store(store, record: dict, waiting: dict, summary: BatchSummary) -> None:
    store.append(record)
    key = record_key(record)
    waiting.pop(key, None)
    if record["status"] == "ok":
        summary.ok += 1
    else:
        summary.failed[key] = record["error"]
