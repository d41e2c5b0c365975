"""Giving freed heap memory back to the system: ``malloc_trim`` once the merger is idle.

A merger iteration allocates and frees arrays of many sizes: every hypothesis whose
maps changed is rendered again (the renders together weigh ~2.2x the local maps at
64 robots), and each re-evaluation builds EvaLIM canvases of its pair's size. glibc
raises its mmap threshold the first time such an array is freed (dynamic
threshold, up to 32 MiB), so these arrays live in the heap, and when an iteration
ends the memory it freed stays resident: free for malloc, counted in the RSS.

Measured on the 64-robot replay fleet (docs/bench/workers.md, "Merger memory"),
that is the iteration's own working set, not lost memory: ``malloc_trim(0)``
after every iteration cut the RSS by 11-33 MiB (of ~200) but the next iteration
touched the same pages again (+5,500 page faults, ~21 MiB, per iteration) and the
merger's CPU time grew by ~10 %. So trimming is not done while the merger is busy:
:class:`Trimmer` trims once the merger has not iterated for ``idle`` seconds (a
fleet whose maps stopped changing, a quiet period), once per such pause. Nothing
else changes: the allocator hands out the same addresses it would have, only the
pages of its free chunks are returned until touched again. On a C library without
``malloc_trim`` (musl, macOS) it does nothing.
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


def rss_mib(pid: int | str = "self") -> float | None:
    """The resident set size of process ``pid`` (default this one) in MiB; None
    without /proc or once it has gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class Trimmer:
    """``malloc_trim`` once per pause: after ``idle`` seconds without an iteration
    (0 or less: never).

    The node calls :meth:`busy` after every iteration and :meth:`maybe` on every
    pass of its loop. ``trims`` counts the calls made, ``seconds`` and
    ``cpu_seconds`` their total wall and CPU time (all in the merger's status file).
    """

    def __init__(self, idle: float = 2.0, *, clock: Any = time.monotonic) -> None:
        self.idle = float(idle)
        self.enabled = self.idle > 0 and _libc_trim() is not None
        self.trims = 0
        self.seconds = self.cpu_seconds = 0.0
        self._clock = clock
        self._since: float | None = None  # when the last iteration ended, untrimmed since

    def busy(self) -> None:
        """An iteration just ended (its freed memory is for the next one, if it comes soon)."""
        self._since = self._clock()

    def maybe(self) -> bool:
        """Trim if enabled, an iteration ran since the last trim and none for ``idle``
        seconds; True if it did."""
        if not self.enabled or self._since is None or self._clock() - self._since < self.idle:
            return False
        self.trim()
        return True

    def trim(self) -> None:
        """Trim now (counted)."""
        self._since = None
        t0, c0 = time.perf_counter(), time.thread_time()
        malloc_trim()
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.thread_time() - c0
        self.trims += 1

    def stats(self) -> dict[str, Any]:
        """Counters for a status file."""
        rss = rss_mib()
        return {"malloc_trim": self.enabled, "idle": self.idle, "trims": self.trims,
                "seconds": round(self.seconds, 4), "cpu_seconds": round(self.cpu_seconds, 4),
                "rss_mib": None if rss is None else round(rss, 1)}
