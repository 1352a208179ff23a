"""glibc malloc tuning for the analysis pass: few arenas, so frames freed across threads are reused.

The reader, detector and odometry threads each allocate and free frame-sized buffers. glibc gives every
thread that meets contention its own heap ("arena", up to 8 per core); freed frames then sit in one
arena while another thread grows its own, and peak RSS climbs with video length (2-minute 640x480
walk, fast profile: 1.6 GB and rising). Two arenas keep it flat at ~1.2 GB and were faster too (18 s
instead of 22 s), see benchmarks/NOTES.md.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import warnings

from ..errors import InputError

__all__ = ["ARENAS_ENV", "limit_malloc_arenas", "release_free_memory"]

ARENAS_ENV = "SEETREK_MALLOC_ARENAS"
_DEFAULT_ARENAS = 2
_M_ARENA_MAX = -8  # mallopt parameter number in glibc's malloc.h


def _arena_count() -> int:
    text = os.environ.get(ARENAS_ENV, "").strip()
    try:
        count = int(text) if text else _DEFAULT_ARENAS
    except ValueError as error:
        raise InputError(f"${ARENAS_ENV} must be an integer (0 leaves malloc alone), got {text!r}") from error
    if count < 0:
        raise InputError(f"${ARENAS_ENV} must be >= 0 (0 leaves malloc alone), got {text!r}")
    return count


@functools.lru_cache(maxsize=None)
def _libc_function(name: str):
    """A function of glibc (``mallopt``, ``malloc_trim``), or None where the C library has none."""
    library = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(library), name) if library else None
    except (OSError, AttributeError):
        return None


def limit_malloc_arenas() -> bool:
    """Cap glibc's malloc arenas for this process at ``$SEETREK_MALLOC_ARENAS`` (default 2; 0: leave alone).

    Process-wide and lasting: it applies to threads that allocate for the first time after the call.
    Returns whether the cap was set (False off glibc, e.g. on macOS, or when disabled).
    """
    count = _arena_count()
    mallopt = _libc_function("mallopt")
    if count == 0 or mallopt is None:
        return False
    if not mallopt(_M_ARENA_MAX, count):
        warnings.warn(f"mallopt(M_ARENA_MAX, {count}) failed; peak memory may grow with video length", stacklevel=2)
        return False
    return True


def release_free_memory() -> None:
    """Give the free pages inside glibc's heaps back to the OS (``malloc_trim(0)``); a no-op off glibc.

    Frames and their float copies are freed in a different order than they were allocated, so the
    heap fills with free holes that no later request fits exactly: on a 2-minute walk the memory in
    use stayed at ~370 MB while the free-but-resident part grew from 115 to 615 MB. Trimming after
    each chunk keeps those holes out of the resident set.
    """
    trim = _libc_function("malloc_trim")
    if trim is not None and _arena_count() != 0:
        trim(0)
