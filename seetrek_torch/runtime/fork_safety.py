"""Fork safety of video decoding: forked processes (DataLoader workers) drop PyAV's per-thread scaler.

PyAV keeps one swscale context per thread (``av.video.frame._thread_local``) with a pool of slice
threads. ``fork`` copies the context but not its threads, so the first RGB conversion in a forked
DataLoader worker waits forever for them. A process that has read a video with PyAV and then forks
workers hit exactly that. After a fork the child therefore starts with an empty per-thread cache.
"""

from __future__ import annotations

import os
import sys
import threading

__all__ = ["drop_inherited_scalers"]

# Never freed: freeing an inherited context would join slice threads that do not exist in the child.
_inherited: list = []


def drop_inherited_scalers() -> None:
    """Give this process a fresh PyAV per-thread scaler cache (a no-op before PyAV is imported)."""
    frame = sys.modules.get("av.video.frame")
    cache = getattr(frame, "_thread_local", None)
    if cache is not None:
        _inherited.append(cache)
        frame._thread_local = threading.local()


os.register_at_fork(after_in_child=drop_inherited_scalers)
