"""The acceptance rule's second opinions, computed ahead on a second core.

``judge`` asks each of ``rule.rival_mergers`` (Hough by default) for its candidates
when another merger produced the best, *after* the first merger has run. For a
one-shot process such as ``remmerg pair`` both are known from the start, so
:func:`ahead` starts those proposals in a thread beside the first merger and, for
the duration of the ``with`` block, registers under their names a merger that
returns the precomputed result for exactly those inputs (the same maps, no
rejected transforms, the same options) and computes anything else as usual. The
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
from concurrent.futures import Future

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


class _Ahead(LocalMerger):
    """Answers one known request from a future, delegates every other."""

    def __init__(self, name: str, real: LocalMerger, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions, future: Future[MergeResult]) -> None:
        self.name, self._real, self._future = name, real, future
        self._a, self._b, self._options = a, b, options

    def propose(self, a: OccupancyGrid, b: OccupancyGrid, rejected: Sequence[Rigid2D] = (),
                options: MergeOptions | None = None) -> MergeResult:
        if a is self._a and b is self._b and not rejected and options == self._options:
            return self._future.result()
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
    jobs = [(n, saved[n](), Future()) for n in names]

    def work() -> None:
        for _, real, fut in jobs:
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(real.propose(a, b, (), options))
                except BaseException as exc:  # noqa: BLE001 - re-raised where it is used
                    fut.set_exception(exc)

    # A daemon thread: a process whose rule never asks for the opinion exits at once.
    threading.Thread(target=work, name="second-opinion", daemon=True).start()
    try:
        for n, real, fut in jobs:
            stand_in = _Ahead(n, real, a, b, options, fut)
            register_merger(n, lambda m=stand_in: m)
        yield
    finally:
        for n, factory in saved.items():
            register_merger(n, factory)
        for _, _, fut in jobs:
            fut.cancel()  # not started yet: never computed
