"""The local engine: worker processes on this machine, each fed one item at a time; a dead worker is replaced."""

from __future__ import annotations

import multiprocessing
from multiprocessing.connection import wait
from typing import Iterator, Optional

from ..errors import SeeTrekError
from .work_queue import WorkQueue
from .worker import serve

__all__ = ["run_local"]


class _LocalWorker:
    """One worker process of the local engine and the item it holds."""

    def __init__(self, context, worker_args: dict, name: str) -> None:
        self.connection, child = context.Pipe()
        self.process = context.Process(target=serve, args=(child, worker_args), daemon=True)
        self.process.start()
        child.close()
        self.name = name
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


def run_local(queue: WorkQueue, worker_args: dict, workers: int) -> Iterator[tuple[dict, str]]:
    """(record, worker) for the items of ``queue`` from a pool of worker processes; the item of a worker that
    dies goes back to the queue, and a fresh worker takes the dead one's place (and name)."""
    # Fork would copy the driver's torch and onnxruntime thread pools; a fork server imports the library once
    # and forks clean workers in milliseconds, where spawn has every worker import torch again.
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
    else:
        context = multiprocessing.get_context("spawn")
    pool: list[_LocalWorker] = []
    free = [f"worker {n}" for n in range(workers, 0, -1)]  # names of the places a new worker can take
    try:
        while queue.remaining or any(w.item is not None for w in pool):
            busy = sum(w.item is not None for w in pool)
            while len(pool) < min(workers, busy + queue.remaining):
                pool.append(_LocalWorker(context, worker_args, free.pop()))
            for w in pool:
                if w.ready and w.item is None and queue.remaining:
                    item = queue.take()
                    # a worker that has just died keeps nothing: it is found below and its item goes back
                    if item is not None and not w.assign(item):
                        queue.give_back(item)
            wait([w.connection for w in pool] + [w.process.sentinel for w in pool])
            for w in list(pool):
                message = w.receive()
                if message is None:
                    if not w.process.is_alive():
                        pool.remove(w)
                        free.append(w.name)
                        w.stop()
                        if not w.ready:
                            raise SeeTrekError(
                                f"a worker process died while starting (exit code {w.process.exitcode}); its "
                                "error is printed above (workers import the main module afresh, so a script "
                                "that calls preprocess outside 'if __name__ == \"__main__\":' fails this way)")
                        if w.item is not None:
                            record = queue.lost(w.item, f"its worker process died (exit code {w.process.exitcode})")
                            if record is not None:
                                yield record, w.name
                elif "setup_error" in message:
                    raise SeeTrekError(f"a worker could not start: {message['setup_error']}")
                elif "ready" in message:
                    w.ready = True
                else:
                    w.item = None
                    yield message, w.name
    finally:
        for w in pool:
            w.stop()
