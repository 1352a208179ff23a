"""The Ray engine: Ray Data actors, each one worker; a local Ray bound to loopback for tests and benchmarks."""

from __future__ import annotations

import json
import os
import sys
import warnings
from typing import Any, Iterator, Optional

from ..errors import ConfigError, MissingDependencyError
from .worker import VideoWorker

__all__ = ["run_ray", "start_local_ray"]

_RAY_LOOPBACK = "127.0.0.1"


# "0": Ray takes loopback as this node's address; on (Linux's default) it takes the machine's network address and
# rewrites a loopback node address it is given into that one. Ray reads it once, when ray is first imported.
_RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class _RayWorker:
    """A Ray Data actor: one :class:`VideoWorker`, items and records as JSON text columns."""

    def __init__(self, worker_args: dict) -> None:
        self.worker = VideoWorker(**worker_args)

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


def run_ray(todo: list[dict], worker_args: dict, workers: int, address: Optional[str]) -> Iterator[dict]:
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
