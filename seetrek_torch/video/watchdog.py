"""The decode watchdog: every open, scan and read of a file runs on a watched thread.

A decoder that produces no frame (and a demuxer no packet) for :func:`decode_timeout` seconds, a stalled
network mount or a decoder stuck in a loop, is abandoned with a VideoReadError instead of hanging a
DataLoader worker or a batch run.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from contextlib import closing
from typing import Callable, Iterator, TypeVar

from ..errors import InputError, VideoReadError


_T = TypeVar("_T")
DECODE_TIMEOUT_ENV = "SEETREK_DECODE_TIMEOUT"


_DEFAULT_DECODE_TIMEOUT = 60.0


def decode_timeout() -> float | None:
    """Seconds a decoder may go without a frame before it is abandoned; None when the watchdog is off.

    ``$SEETREK_DECODE_TIMEOUT`` (read on every open, scan and read, so DataLoader and batch workers
    inherit it) overrides the default of 60 s; ``0`` turns the watchdog off.
    """
    text = os.environ.get(DECODE_TIMEOUT_ENV, "").strip()
    try:
        seconds = float(text) if text else _DEFAULT_DECODE_TIMEOUT
    except ValueError as error:
        raise InputError(f"${DECODE_TIMEOUT_ENV} must be a number of seconds, got {text!r}") from error
    if not seconds >= 0:
        raise InputError(f"${DECODE_TIMEOUT_ENV} must be >= 0, got {text!r}")
    return seconds or None


_ABANDONED: list[threading.Thread] = []


_ABANDONED_LOCK = threading.Lock()


def stalled_decoders() -> int:
    """Decoder threads of this process that were abandoned and are still running.

    Python cannot stop a thread, so a decoder stuck in native code keeps its core; a worker process
    that sees a non-zero count can retire and be replaced.
    """
    with _ABANDONED_LOCK:
        _ABANDONED[:] = [thread for thread in _ABANDONED if thread.is_alive()]
        return len(_ABANDONED)


_ITEM, _END, _ERROR = "item", "end", "error"


class _DecodeThread(threading.Thread):
    """Runs one decoding job, handing its items over one at a time and noting the time of each step."""

    def __init__(self, job: Callable[[], Iterator], name: str) -> None:
        super().__init__(name=f"seetrek-decode {name}", daemon=True)
        self.job = job
        self.handoff: queue.Queue = queue.Queue(maxsize=1)  # one item in flight keeps memory as before
        self.stop = threading.Event()
        self.last_progress = time.monotonic()

    def run(self) -> None:
        items = None
        try:
            items = self.job()
            for item in items:
                if not self._hand_over(_ITEM, item):
                    return
            self._hand_over(_END, None)
        except BaseException as error:  # re-raised in the consumer's thread
            self._hand_over(_ERROR, error)
        finally:
            if hasattr(items, "close"):
                items.close()

    def _hand_over(self, kind: str, value) -> bool:
        """Queue ``(kind, value)``; False when the consumer has gone."""
        while not self.stop.is_set():
            try:
                self.handoff.put((kind, value), timeout=0.1)
            except queue.Full:
                continue
            self.last_progress = time.monotonic()  # the consumer may have kept it waiting
            return True
        return False


def beat() -> None:
    """Record progress of the decoding job running on this thread, if it is watched."""
    thread = threading.current_thread()
    if isinstance(thread, _DecodeThread):
        thread.last_progress = time.monotonic()


def watched(job: Callable[[], Iterator[_T]], name: str, on_stall: Callable[[], None] | None = None) -> Iterator[_T]:
    """The items of ``job()``, produced on a :class:`_DecodeThread` that is abandoned when it stalls.

    Raises:
        VideoReadError: no progress for :func:`decode_timeout` seconds (after ``on_stall()``).
    """
    timeout = decode_timeout()
    if timeout is None:
        yield from job()
        return
    thread = _DecodeThread(job, name)
    thread.start()
    try:
        while True:
            waited = time.monotonic() - thread.last_progress
            try:
                kind, value = thread.handoff.get(timeout=max(timeout - waited, 0.01))
            except queue.Empty:
                if time.monotonic() - thread.last_progress < timeout:
                    continue
                with _ABANDONED_LOCK:
                    _ABANDONED.append(thread)
                if on_stall is not None:
                    on_stall()
                raise VideoReadError(f"{name}: the decoder made no progress for {timeout:g} s and was "
                                     f"abandoned (${DECODE_TIMEOUT_ENV} sets the limit)") from None
            if kind == _ERROR:
                raise value
            if kind == _END:
                return
            yield value
    finally:
        thread.stop.set()


def first_item(items: Iterator[_T]) -> _T:
    """The first item of a watched job, closing it."""
    with closing(items) as iterator:
        return next(iterator)
