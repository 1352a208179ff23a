"""Stage overlap for the analysis pass: a prefetching reader thread and explicit thread budgets."""

from __future__ import annotations

import os
import queue
import threading
from contextlib import contextmanager
from typing import Iterable, Iterator, Optional, TypeVar

import torch

__all__ = ["prefetch", "torch_threads", "available_cores"]

T = TypeVar("T")
_DONE = object()


@contextmanager
def prefetch(items: Iterable[T], depth: int = 2, name: str = "seetrek-reader") -> Iterator[Iterator[T]]:
    """Iterate ``items`` in a background thread named ``name``, at most ``depth`` items ahead.

    Decoding releases the GIL, so the next chunk is decoded while the caller works on this one.
    An exception in the producer is raised in the consumer; leaving the block early stops it.
    """
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None)):
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which re-raises it
            put((_DONE, exc))
            return
        put((_DONE, None))

    worker = threading.Thread(target=produce, name=name, daemon=True)
    worker.start()

    def consume() -> Iterator[T]:
        while True:
            item, error = buffer.get()
            if error is not None:
                raise error
            if item is _DONE:
                return
            yield item

    try:
        yield consume()
    finally:
        stop.set()
        worker.join(timeout=5)


@contextmanager
def torch_threads(count: Optional[int]) -> Iterator[None]:
    """Run the block with ``count`` torch intra-op threads (None: unchanged), then restore."""
    if count is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def available_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one), for thread budgets."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
