"""The acceptance rule's second opinions, computed ahead on a second core.

``judge`` asks each of ``rule.rival_mergers`` (Hough by default) for its candidates
when another merger produced the best, *after* the first merger has run. For a
one-shot process such as ``remmerg pair`` both are known from the start, so
:func:`ahead` starts those proposals in a thread beside the first merger and, for
the duration of the ``with`` block, registers under their names a merger that
returns the precomputed result for exactly those inputs (the same maps, no
rejected transforms, the same options; computed on the spot if the thread has not
started it yet) and computes anything else as usual. The
result is the same object the rule would have computed (the mergers are
deterministic), so the verdict does not change; only the wall time does, when a
second core is free. Proposals the rule does not ask for are abandoned
(a daemon thread: the process does not wait for them).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator, Sequence

from remmerg.local_merging.local_merger import (
    LocalMerger,
    MergeOptions,
    MergeResult,
    merger_factory,
    register_merger,
)
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D

__all__ = ["ahead"]


class _Slot:
    """One proposal computed by the background thread, or cancelled before it starts
    (the part of ``concurrent.futures.Future`` used here, without importing that
    package into every ``remmerg pair`` process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._state = "pending"  # -> "running" -> "done", or -> "cancelled"
        self._value: MergeResult | None = None
        self._error: BaseException | None = None

    def start(self) -> bool:
        """Claim the slot for computing; False when it was cancelled."""
        with self._lock:
            if self._state != "pending":
                return False
            self._state = "running"
            return True

    def cancel(self) -> None:
        """Never compute it, unless it has started."""
        with self._lock:
            if self._state == "pending":
                self._state = "cancelled"

    def finish(self, value: MergeResult | None, error: BaseException | None = None) -> None:
        self._value, self._error, self._state = value, error, "done"
        self._done.set()

    def take(self) -> MergeResult | None:
        """The proposal, waiting for it (its exception re-raised); None when the
        thread had not started it: the caller computes it (and the thread skips it)."""
        with self._lock:
            if self._state in ("pending", "cancelled"):
                self._state = "cancelled"
                return None
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value


class _Ahead(LocalMerger):
    """Answers one known request from the background slot, delegates every other."""

    def __init__(self, name: str, real: LocalMerger, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions, slot: _Slot) -> None:
        self.name, self._real, self._slot = name, real, slot
        self._a, self._b, self._options = a, b, options

    def propose(self, a: OccupancyGrid, b: OccupancyGrid, rejected: Sequence[Rigid2D] = (),
                options: MergeOptions | None = None) -> MergeResult:
        if a is self._a and b is self._b and not rejected and options == self._options:
            got = self._slot.take()
            if got is not None:
                return got
        return self._real.propose(a, b, rejected, options)

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid, options: MergeOptions) -> MergeResult:
        raise NotImplementedError  # propose is overridden


@contextlib.contextmanager
def ahead(names: Sequence[str], a: OccupancyGrid, b: OccupancyGrid,
          options: MergeOptions) -> Iterator[None]:
    """Compute ``names``' proposals for (a, b) in the background while the block runs."""
    names = [n for n in dict.fromkeys(names)]
    if not names or (os.cpu_count() or 1) < 2:
        yield
        return
    saved = {n: merger_factory(n) for n in names}
    jobs = [(n, saved[n](), _Slot()) for n in names]

    def work() -> None:
        for _, real, slot in jobs:
            if slot.start():
                try:
                    slot.finish(real.propose(a, b, (), options))
                except BaseException as exc:  # noqa: BLE001 - re-raised where it is used
                    slot.finish(None, exc)

    # A daemon thread: a process whose rule never asks for the opinion exits at once.
    threading.Thread(target=work, name="second-opinion", daemon=True).start()
    try:
        for n, real, slot in jobs:
            stand_in = _Ahead(n, real, a, b, options, slot)
            register_merger(n, lambda m=stand_in: m)
        yield
    finally:
        for n, factory in saved.items():
            register_merger(n, factory)
        for _, _, slot in jobs:
            slot.cancel()  # not started yet: never computed
