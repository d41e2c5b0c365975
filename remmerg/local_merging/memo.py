"""A local merger that remembers its proposals: the same maps, the same answer.

A parameter sweep runs the engine many times over one fleet, and most local merges
repeat: the same two maps (the same rendered items) under options that do not
change the search. :class:`MemoMerger` wraps any merger and keeps the raw output of
its search (:meth:`LocalMerger._propose`) by the two maps' contents and the
merger's :meth:`~LocalMerger.proposal_key`. The rejected list is not part of the
key because it is applied after the search, by :meth:`LocalMerger.propose`, so a
cached search gives exactly the result a fresh one would, whatever was rejected.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

from ..maps.grid import OccupancyGrid
from .local_merger import Candidate, LocalMerger, MergeOptions, MergeResult

__all__ = ["MemoMerger", "grid_key"]


def grid_key(grid: OccupancyGrid) -> bytes:
    """A digest of everything a merger can read from ``grid``: cells, lattice and
    the probability thresholds of its tri-state view."""
    h = hashlib.blake2b(digest_size=16)
    lat = grid.lattice
    o = lat.origin
    h.update(repr((lat.shape, lat.resolution, o.x, o.y, o.yaw, grid.occupied_thresh,
                   grid.free_thresh, grid.logodds.dtype.str)).encode())
    h.update(grid.logodds.tobytes())
    return h.digest()


class MemoMerger(LocalMerger):
    """``inner`` with its searches remembered (see the module docstring).

    ``hits`` and ``misses`` count the searches served from memory and run.
    """

    def __init__(self, inner: LocalMerger) -> None:
        self.inner = inner
        self.name = inner.name
        self.hits = 0
        self.misses = 0
        self._memo: dict[tuple[object, ...], Sequence[Candidate] | MergeResult] = {}

    def proposal_key(self, options: MergeOptions) -> tuple[object, ...]:
        return self.inner.proposal_key(options)

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions) -> Sequence[Candidate] | MergeResult:
        key = (grid_key(a), grid_key(b), self.inner.proposal_key(options))
        raw = self._memo.get(key)
        if raw is None:
            self.misses += 1
            raw = self.inner._propose(a, b, options)
            raw = raw if isinstance(raw, MergeResult) else tuple(raw)
            self._memo[key] = raw
            return raw
        self.hits += 1
        return raw
