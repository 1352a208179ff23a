"""Dataset preprocessing: a manifest of videos -> one VideoAnalysis record per video, on a process pool or Ray Data."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import re
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence, Union

import torch

from .analysis import analyze_source
from .cache import AnalysisCache
from .config import SeeTrekConfig
from .errors import ConfigError, InputError, MissingDependencyError, SeeTrekError
from .module import SeeTrek
from .png import encode_png
from .records import FORMATS, open_store, read_records, record_key, write_atomically
from .selection import valid_mask
from .video import DECODE_TIMEOUT_ENV, decode_timeout, stalled_decoders
from .pipeline import available_cores

__all__ = ["preprocess", "read_manifest", "read_records", "start_local_ray", "BatchSummary", "ENGINES", "FORMATS"]

ENGINES = ("local", "ray")
_RAY_LOOPBACK = "127.0.0.1"
# "0": Ray takes loopback as this node's address; on (Linux's default) it takes the machine's network address and
# rewrites a loopback node address it is given into that one. Ray reads it once, when ray is first imported.
_RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
_ITEM_KEYS = ("video", "id", "intrinsics", "bounds")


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


# --------------------------------------------------------------------------- manifest


def _item(entry: Any, where: str, folder: Path) -> dict:
    if isinstance(entry, (str, os.PathLike)):
        entry = {"video": os.fspath(entry)}
    if not isinstance(entry, dict) or not isinstance(entry.get("video"), str) or not entry["video"]:
        raise InputError(f"manifest {where}: expected a path or an object with a 'video' path, got {entry!r}")
    if entry.get("id") is not None and not isinstance(entry["id"], str):
        raise InputError(f"manifest {where}: 'id' must be a string, got {entry['id']!r}")
    item = {key: entry[key] for key in _ITEM_KEYS if entry.get(key) is not None}
    item["key"] = item.get("id", item["video"])
    item["path"] = os.fspath(folder / item["video"])  # absolute paths stay as they are
    return item


def read_manifest(manifest: Union[str, os.PathLike, Sequence]) -> list[dict]:
    """The items of a manifest, checked for structure (each video's settings are checked when it is processed).

    Args:
        manifest: a ``.jsonl`` file with one object per line, ``{"video": path, "id"?: str,
            "intrinsics"?: 3x3 | [fx, fy, cx, cy] | {fx, fy, cx, cy}, "bounds"?: [start_s, end_s]}``
            (other keys are ignored); any other text file with one video path per line (blank lines
            and ``#`` comments skipped); or a list of paths and such objects. Relative paths in a file
            are relative to the file's folder.

    Returns:
        the items, each with its ``key`` (``id``, else ``video``) and resolved ``path``.

    Raises:
        InputError: an unreadable manifest, a malformed line, or two items with the same key.
    """
    if isinstance(manifest, (str, os.PathLike)):
        path = Path(manifest)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as error:
            raise InputError(f"manifest {path}: cannot be read ({error})") from error
        entries = []
        for number, line in enumerate(lines, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            if path.suffix == ".jsonl":
                try:
                    line = json.loads(line)
                except json.JSONDecodeError as error:
                    raise InputError(f"manifest {path} line {number}: invalid JSON ({error})") from error
            entries.append((line if isinstance(line, dict) else line.strip(), f"{path} line {number}"))
        folder = path.resolve().parent
    elif isinstance(manifest, Sequence):
        entries = [(entry, f"item {index}") for index, entry in enumerate(manifest)]
        folder = Path.cwd()
    else:
        raise InputError(f"manifest must be a file or a list, got {type(manifest).__name__}")
    items, seen = [], {}
    for entry, where in entries:
        item = _item(entry, where, folder)
        if item["key"] in seen:
            raise InputError(f"manifest {where}: {item['key']!r} is listed twice (first at {seen[item['key']]}); "
                             "give each entry an 'id'")
        seen[item["key"]] = where
        items.append(item)
    return items


# --------------------------------------------------------------------------- the work on one video


def _safe_name(key: str) -> str:
    """A folder name for an item: its file stem, made safe, and a hash of its key (stems repeat across folders)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(key).stem)[:60] or "video"
    return f"{stem}-{hashlib.sha1(key.encode()).hexdigest()[:10]}"


class _Worker:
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
            valid_mask(analysis.frame_indices, analysis.fps, bounds, analysis.step_ok)  # a bad bounds entry fails here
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


# --------------------------------------------------------------------------- engines


def _serve(connection, worker_args: dict) -> None:
    """A local worker process: items in, records out, until told to stop."""
    try:
        worker = _Worker(**worker_args)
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


class _LocalWorker:
    """One worker process of the local engine and the item it holds."""

    def __init__(self, context, worker_args: dict) -> None:
        self.connection, child = context.Pipe()
        self.process = context.Process(target=_serve, args=(child, worker_args), daemon=True)
        self.process.start()
        child.close()
        self.item: Optional[dict] = None
        self.ready = False

    def assign(self, item: dict) -> bool:
        """Send ``item``; False if the process has already gone."""
        try:
            self.connection.send(item)
        except OSError:
            return False
        self.item = item
        return True

    def receive(self) -> Optional[dict]:
        """The next message, or None when there is none (or the process has gone)."""
        try:
            return self.connection.recv() if self.connection.poll() else None
        except (EOFError, OSError):
            return None

    def stop(self) -> None:
        if self.process.is_alive():
            try:
                self.connection.send(None)
            except OSError:
                pass
            self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.connection.close()


def _lost(item: dict, why: str) -> dict:
    record = {key: item[key] for key in ("video", "id") if key in item}
    return {**record, "status": "error", "error": f"WorkerLost: {why}", "seconds": 0.0}


def _run_local(todo: list[dict], worker_args: dict, workers: int) -> Iterator[dict]:
    """Records of ``todo`` from a pool of worker processes; a worker that dies costs only its item."""
    # Fork would copy the driver's torch and onnxruntime thread pools; a fork server imports the library once
    # and forks clean workers in milliseconds, where spawn has every worker import torch again.
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
    else:
        context = multiprocessing.get_context("spawn")
    pending = list(reversed(todo))
    pool: list[_LocalWorker] = []
    try:
        while pending or any(w.item is not None for w in pool):
            busy = sum(w.item is not None for w in pool)
            while len(pool) < min(workers, busy + len(pending)):
                pool.append(_LocalWorker(context, worker_args))
            for w in pool:
                # a worker that has just died keeps nothing: it is found below and the item stays pending
                if w.ready and w.item is None and pending and w.assign(pending[-1]):
                    pending.pop()
            wait([w.connection for w in pool] + [w.process.sentinel for w in pool])
            for w in list(pool):
                message = w.receive()
                if message is None:
                    if not w.process.is_alive():
                        pool.remove(w)
                        w.stop()
                        if not w.ready:
                            raise SeeTrekError(
                                f"a worker process died while starting (exit code {w.process.exitcode}); its "
                                "error is printed above (workers import the main module afresh, so a script "
                                "that calls preprocess outside 'if __name__ == \"__main__\":' fails this way)")
                        if w.item is not None:
                            yield _lost(w.item, f"its worker process died (exit code {w.process.exitcode})")
                elif "setup_error" in message:
                    raise SeeTrekError(f"a worker could not start: {message['setup_error']}")
                elif "ready" in message:
                    w.ready = True
                else:
                    w.item = None
                    yield message
    finally:
        for w in pool:
            w.stop()


class _RayWorker:
    """A Ray Data actor: one :class:`_Worker`, items and records as JSON text columns."""

    def __init__(self, worker_args: dict) -> None:
        self.worker = _Worker(**worker_args)

    def __call__(self, batch: dict) -> dict:
        import numpy as np

        records = [json.dumps(self.worker(json.loads(text)), allow_nan=False) for text in batch["item"]]
        return {"record": np.array(records, dtype=object)}


def _import_ray():
    try:
        import ray
        import ray.data
    except ImportError as error:
        raise MissingDependencyError(f"engine='ray' needs Ray Data: pip install 'seetrek_torch[ray]' ({error})") \
            from error
    return ray


def start_local_ray(**options: Any) -> None:
    """Start a Ray instance of this process's own on this machine, with every address on loopback (127.0.0.1).

    What ``preprocess(engine="ray")`` starts when no cluster is named (no ``ray_address``, no ``$RAY_ADDRESS``);
    the tests and benchmarks start theirs with it too. Ray would otherwise listen on the machine's network
    address, even when given ``_node_ip_address="127.0.0.1"`` (it rewrites loopback to that address), unless
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which Ray reads once, when ``ray`` is first imported. So this sets
    the variable in ``os.environ`` when Ray is not imported yet: Ray's own processes inherit it, and so does the
    rest of this process, which therefore should not join a multi-node cluster as a driver afterwards. If Ray was
    imported before without it, Ray starts on the machine's address and a warning says so.

    Args:
        options: for ``ray.init``, e.g. ``num_cpus=2``.
    """
    fixed = sorted({"address", "_node_ip_address"} & set(options))
    if fixed:
        raise ConfigError(f"start_local_ray: {fixed} cannot be given: it starts a local Ray on {_RAY_LOOPBACK}; "
                          "to join a cluster, pass preprocess(ray_address=...) or call ray.init yourself")
    if "ray" not in sys.modules:
        os.environ[_RAY_CLUSTER_ENV] = "0"
    ray = _import_ray()
    ray.init(**{"include_dashboard": False, "logging_level": "WARNING", **options},
             address="local", _node_ip_address=_RAY_LOOPBACK)
    node = ray.util.get_node_ip_address()
    if node != _RAY_LOOPBACK:
        warnings.warn(f"Ray was imported before {_RAY_CLUSTER_ENV}=0 was set: the local Ray listens on {node}, not "
                      f"{_RAY_LOOPBACK}; set the variable before importing ray", stacklevel=2)


def _run_ray(todo: list[dict], worker_args: dict, workers: int, address: Optional[str]) -> Iterator[dict]:
    """Records of ``todo`` from Ray Data ``map_batches`` over an actor pool of ``workers`` actors."""
    # before Ray is imported no session can exist, and a local start has to import Ray itself (start_local_ray)
    started = "ray" not in sys.modules or not _import_ray().is_initialized()
    if started and address is None and not os.environ.get("RAY_ADDRESS"):
        start_local_ray()
    elif started:
        _import_ray().init(address=address, include_dashboard=False, logging_level="WARNING")
    ray = _import_ray()
    context = ray.data.DataContext.get_current()
    saved = context.max_errored_blocks, context.enable_progress_bars
    # an item whose actor died three times is given up (and recorded as lost), not the whole run
    context.max_errored_blocks, context.enable_progress_bars = -1, False
    try:
        if worker_args["threads"] is None:
            worker_args = {**worker_args, "threads": max(1, int(ray.cluster_resources().get("CPU", 1)) // workers)}
        dataset = ray.data.from_items([{"item": json.dumps(item)} for item in todo], override_num_blocks=len(todo))
        # one video in flight per actor: videos take seconds, and a queue behind a long one would idle the others
        pool = ray.data.ActorPoolStrategy(size=workers, max_tasks_in_flight_per_actor=1)
        with warnings.catch_warnings():
            # max_task_retries has no named replacement yet, and Ray Data's default retries a poison video forever
            warnings.filterwarnings("ignore", message=".*ray_remote_args.*deprecated")
            dataset = dataset.map_batches(_RayWorker, fn_constructor_kwargs={"worker_args": worker_args}, batch_size=1,
                                          compute=pool, num_cpus=worker_args["threads"], max_task_retries=2)
        for row in dataset.iter_rows():
            yield json.loads(row["record"])
    finally:
        context.max_errored_blocks, context.enable_progress_bars = saved
        if started:
            ray.shutdown()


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
        cache_dir: share analyses with an :class:`~seetrek_torch.cache.AnalysisCache` there (for instance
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
            records = (_run_local(todo, worker_args, workers) if engine == "local"
                       else _run_ray(todo, worker_args, workers, ray_address))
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
            _store(store, _lost(item, "no result came back from its worker, which died repeatedly"), waiting,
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
