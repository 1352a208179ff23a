"""The Ray engine: a pool of Ray actors, each one worker fed one item at a time; a lost actor is replaced.

An actor lost with its item (its node gone, its process killed, Ray's OOM killer) gives the item back to the
queue, for another actor in the same run; an actor that cannot start (its constructor raised) stops the run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Iterator, Optional

from ..errors import ConfigError, SeeTrekError
from .ray_session import open_session
from .work_queue import WorkQueue
from .worker import VideoWorker, error_record

__all__ = ["run_ray", "START_TIMEOUT"]

START_TIMEOUT = 600.0  # seconds the run waits with work to do and no actor running (e.g. every node gone)


class _RayWorker:
    """A Ray actor: one :class:`VideoWorker`."""

    def __init__(self, worker_args: dict) -> None:
        self.worker = VideoWorker(**worker_args)

    def node(self) -> str:
        """The id of the node this actor runs on (and a sign that it has started)."""
        import ray

        return ray.get_runtime_context().get_node_id()

    def process(self, item: dict) -> dict:
        return self.worker(item)


@dataclass
class _Actor:
    handle: Any
    call: Any  # the reference of its one call in flight: node() while it starts, then process(item)
    node: Optional[str] = None
    item: Optional[dict] = None


def _largest_node(ray) -> int:
    return max((int(node["Resources"].get("CPU", 0)) for node in ray.nodes() if node["Alive"]), default=0)


def run_ray(queue: WorkQueue, worker_args: dict, workers: int, address: Optional[str]) -> Iterator[tuple[dict, str]]:
    """(record, node) for the items of ``queue`` from a pool of ``workers`` Ray actors of ``threads`` CPUs each."""
    with open_session(address) as ray:
        if worker_args["threads"] is None:
            worker_args = {**worker_args, "threads": max(1, int(ray.cluster_resources().get("CPU", 1)) // workers)}
        threads, largest = worker_args["threads"], _largest_node(ray)
        if threads > largest:
            raise ConfigError(f"threads={threads}: each Ray actor reserves that many CPUs on one node, and the "
                              f"largest node of the cluster has {largest}")
        actor_class = ray.remote(num_cpus=threads, max_restarts=0, max_task_retries=0)(_RayWorker)
        pool: list[_Actor] = []
        running_since = time.monotonic()  # the last moment an actor was known to run
        try:
            while queue.remaining or any(a.item is not None for a in pool):
                busy = sum(a.item is not None for a in pool)
                while len(pool) < min(workers, busy + queue.remaining):
                    handle = actor_class.remote(worker_args)
                    pool.append(_Actor(handle, handle.node.remote()))
                for actor in pool:
                    if actor.node is not None and actor.item is None and queue.remaining:
                        actor.item = queue.take()
                        if actor.item is not None:
                            actor.call = actor.handle.process.remote(actor.item)
                calls = [a.call for a in pool if a.item is not None or a.node is None]
                done = ray.wait(calls, num_returns=1, timeout=10.0)[0] if calls else []
                if any(a.node is not None for a in pool):
                    running_since = time.monotonic()
                elif time.monotonic() - running_since > START_TIMEOUT:
                    raise SeeTrekError(f"no Ray actor has run for {START_TIMEOUT:.0f} s ({len(pool)} waiting to "
                                       f"start, {threads} CPUs each): what is done is recorded, a rerun goes on")
                for actor in [a for a in pool if a.call in done]:
                    yield from _finish(ray, actor, pool, queue)
        finally:
            for actor in pool:
                ray.kill(actor.handle)


def _finish(ray, actor: _Actor, pool: list[_Actor], queue: WorkQueue) -> Iterator[tuple[dict, str]]:
    """Take the result of ``actor``'s call: it has started, or its record, or it was lost (and leaves the pool)."""
    try:
        result = ray.get(actor.call)
    except ray.exceptions.RayTaskError as error:  # process() itself raised: a bug, that item's error record
        if actor.item is None:
            raise SeeTrekError(f"a Ray actor could not start: {error}") from error
        cause = getattr(error, "cause", None) or error
        item, actor.item = actor.item, None
        yield error_record(item, f"{type(cause).__name__}: {cause}"), actor.node
        return
    except ray.exceptions.RayError as error:
        if getattr(error, "actor_init_failed", False):
            raise SeeTrekError(f"a Ray actor could not start: {error}") from error
        pool.remove(actor)
        ray.kill(actor.handle)
        if actor.item is not None:
            why = str(error).splitlines()[-1].strip() or type(error).__name__
            record = queue.lost(actor.item, f"its Ray actor was lost ({type(error).__name__}: {why})")
            if record is not None:
                yield record, actor.node
        return
    if actor.node is None:
        actor.node = f"node {result[:8]}"
    else:
        actor.item = None
        yield result, actor.node
