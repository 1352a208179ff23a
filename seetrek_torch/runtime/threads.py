"""Stage overlap for the analysis pass: a prefetching reader thread, an ordered map on threads, and explicit
thread budgets."""

from __future__ import annotations

import os
import queue
import threading
from collections import deque
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, Optional, Sequence, TypeVar

import torch

__all__ = ["prefetch", "map_ahead", "torch_threads", "available_cores"]

T = TypeVar("T")
R = TypeVar("R")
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


def map_ahead(function: Callable[[T], R], items: Sequence[T], threads: int, ahead: int,
              name: str = "seetrek-map") -> Iterator[R]:
    """``function(item)`` of each of ``items``, in order, at most ``ahead`` of them done or in work at a time on
    ``threads`` daemon threads named ``name`` (a call that hangs keeps no process from exiting); a call's
    exception is raised in its turn. Closing the iterator stops the threads once their current call is done."""
    ahead = max(1, ahead)
    results: dict[int, tuple[R | None, BaseException | None]] = {}
    waiting: deque[int] = deque()  # places handed out, not yet taken by a thread
    ready = threading.Condition()
    stopped = False

    def work() -> None:
        while True:
            with ready:
                ready.wait_for(lambda: waiting or stopped)
                if stopped:
                    return
                place = waiting.popleft()
            try:
                outcome = (function(items[place]), None)
            except BaseException as error:  # noqa: BLE001 - raised in the consumer, in its turn
                outcome = (None, error)
            with ready:
                results[place] = outcome
                ready.notify_all()

    for _ in range(max(1, threads)):
        threading.Thread(target=work, name=name, daemon=True).start()
    handed = 0
    try:
        for place in range(len(items)):
            with ready:
                while handed < min(place + ahead, len(items)):
                    waiting.append(handed)
                    handed += 1
                ready.notify_all()
                ready.wait_for(lambda: place in results)
                result, error = results.pop(place)
            if error is not None:
                raise error
            yield result
    finally:
        with ready:
            stopped = True
            ready.notify_all()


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
