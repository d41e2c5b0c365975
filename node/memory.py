"""Giving freed heap memory back to the system: ``malloc_trim`` between iterations.

A merger iteration allocates and frees arrays of many sizes: every hypothesis whose
maps changed is rendered again (the renders together weigh ~2.4x the local maps at
64 robots), and each re-evaluation builds EvaLIM canvases of its pair's size. glibc
raises its mmap threshold the first time such an array is freed (dynamic threshold,
up to 32 MiB), so from then on these arrays live in the heap, and the holes they
leave stay resident: free for malloc, but counted in the process's RSS. Measured on
the 64-robot replay fleet (docs/bench/workers.md), that free-but-resident memory
was 25-30 MiB of a 205 MiB merger; ``malloc_trim(0)`` releases the pages of every
free chunk of every arena (``MADV_DONTNEED``) and takes a few milliseconds.

:class:`Trimmer` calls it at most once per ``interval`` seconds, from the node's
main loop after an iteration. Nothing else changes: the allocator hands out the
same addresses it would have, only their pages are returned until touched again.
On a C library without ``malloc_trim`` (musl, macOS) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time
from typing import Any

__all__ = ["Trimmer", "malloc_trim", "rss_mib"]

_TRIM: Any = None
_LOADED = False


def _libc_trim() -> Any:
    """glibc's ``malloc_trim``, or None."""
    global _TRIM, _LOADED
    if not _LOADED:
        _LOADED = True
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            fn = libc.malloc_trim
        except (OSError, AttributeError):
            fn = None
        if fn is not None:
            fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
        _TRIM = fn
    return _TRIM


def malloc_trim() -> bool | None:
    """Return the free heap pages of every arena to the system.

    True if memory was released, False if there was none to release, None when the
    C library has no ``malloc_trim``.
    """
    fn = _libc_trim()
    if fn is None:
        return None
    return bool(fn(0))


def rss_mib() -> float | None:
    """This process's resident set size in MiB (None without /proc)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class Trimmer:
    """``malloc_trim`` at most every ``interval`` seconds (0 or less: never).

    ``trims`` counts the calls made, ``seconds`` and ``cpu_seconds`` their total wall
    and CPU time (all in the merger's status file).
    """

    def __init__(self, interval: float = 1.0, *, clock: Any = time.monotonic) -> None:
        self.interval = float(interval)
        self.enabled = self.interval > 0 and _libc_trim() is not None
        self.trims = 0
        self.seconds = self.cpu_seconds = 0.0
        self._clock = clock
        self._last = float("-inf")

    def maybe(self) -> bool:
        """Trim if enabled and ``interval`` has passed since the last trim; True if it did."""
        if not self.enabled:
            return False
        now = self._clock()
        if now - self._last < self.interval:
            return False
        t0, c0 = time.perf_counter(), time.thread_time()
        malloc_trim()
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.thread_time() - c0
        self.trims += 1
        self._last = now
        return True

    def stats(self) -> dict[str, Any]:
        """Counters for a status file."""
        rss = rss_mib()
        return {"malloc_trim": self.enabled, "interval": self.interval, "trims": self.trims,
                "seconds": round(self.seconds, 4), "cpu_seconds": round(self.cpu_seconds, 4),
                "rss_mib": None if rss is None else round(rss, 1)}
