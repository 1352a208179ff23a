"""A run's progress as it goes: done / failed / lost, the rate and the ETA, on one line of stderr."""

from __future__ import annotations

import sys
import time
from typing import Optional, TextIO

__all__ = ["Progress"]


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else \
        f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds} s"


class Progress:
    """``seetrek batch: 1204/100000 done, 3 failed, 0 lost, 2.10 videos/s, ETA 13h04m``.

    On a terminal the line is rewritten in place (at most 5 times a second); elsewhere (a log file) a line is
    printed for the first record and then every ``interval`` seconds. The rate is this run's: records per
    second since its first item was handed out.

    Args:
        total: items in the manifest; done_before: those recorded by earlier runs.
        enabled: False prints nothing.
    """

    def __init__(self, total: int, done_before: int, enabled: bool = True, stream: Optional[TextIO] = None,
                 interval: float = 10.0) -> None:
        self.total, self.done_before, self.enabled = total, done_before, enabled
        self.stream = stream or sys.stderr
        self.interval = 0.2 if self.stream.isatty() else interval
        self.start = time.perf_counter()
        self.shown = -float("inf")

    def line(self, processed: int, failed: int, lost: int) -> str:
        """The progress after ``processed`` records of this run, ``failed`` and ``lost`` of them."""
        elapsed = time.perf_counter() - self.start
        rate = processed / elapsed if elapsed > 0 else 0.0
        left = self.total - self.done_before - processed
        eta = _duration(left / rate) if rate > 0 else "?" if left else _duration(0)
        return (f"seetrek batch: {self.done_before + processed}/{self.total} done, {failed} failed, {lost} lost, "
                f"{rate:.2f} videos/s, ETA {eta}")

    def update(self, processed: int, failed: int, lost: int, final: bool = False) -> None:
        """Show the progress if it is time to (always when ``final``)."""
        now = time.perf_counter()
        if not self.enabled or not (final or now - self.shown >= self.interval):
            return
        self.shown = now
        text = self.line(processed, failed, lost)
        if self.stream.isatty():
            self.stream.write("\r\x1b[K" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
