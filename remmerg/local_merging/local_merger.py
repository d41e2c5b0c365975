"""The local-merger interface: two maps in, scored candidate transforms out.

A local merger (thesis 3.3) proposes rigid transforms placing map ``b`` in map
``a``'s world frame, each scored by EvaLIM. "No acceptable merge" is a normal
result: a :class:`MergeResult` with no candidates is falsy and carries a reason.

Subclasses implement one hook, :meth:`LocalMerger._propose`, returning any
number of scored candidates; the base class validates the input, drops candidates
that coincide with a rejected hypothesis of the pair, removes near-duplicates and
returns the best ``hset``, best first.
"""

from __future__ import annotations

import math
import threading
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields, replace

from ..errors import MapFormatError
from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .evalim import (
    DEFAULT_D_MAX,
    DEFAULT_MIN_OVERLAP,
    DEFAULT_MIN_OVERLAP_FRACTION,
    DEFAULT_W_OCC,
    EvalResult,
    PairEvaluator,
)

__all__ = [
    "Candidate",
    "LocalMerger",
    "MergeOptions",
    "MergeResult",
    "available_mergers",
    "get_merger",
    "merger_factory",
    "register_merger",
]

DEFAULT_HSET = 16
DEFAULT_THRESHOLD = 0.95


@dataclass(frozen=True, slots=True)
class MergeOptions:
    """Options shared by every local merger (defaults: the thesis's chosen ones)."""

    hset: int = DEFAULT_HSET
    d_max: int = DEFAULT_D_MAX
    w_occ: float = DEFAULT_W_OCC
    threshold: float = DEFAULT_THRESHOLD
    min_overlap: int = DEFAULT_MIN_OVERLAP
    min_overlap_fraction: float = DEFAULT_MIN_OVERLAP_FRACTION
    #: A candidate within this many cells (of the coarser map) and degrees of a
    #: rejected transform of the pair is not proposed again.
    reject_cells: float = 1.5
    reject_degrees: float = 1.5
    #: Seed for any randomness (RANSAC, sampling); None draws from the OS.
    seed: int | None = 0
    #: Soft wall-clock budget in seconds for one proposal (None: no budget).
    time_budget: float | None = None

    def __post_init__(self) -> None:
        if self.hset < 1:
            raise ValueError(f"hset must be >= 1, got {self.hset}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {self.threshold}")

    def evaluator(self, a: OccupancyGrid, b: OccupancyGrid) -> PairEvaluator:
        """An EvaLIM evaluator for the pair with these options.

        For two frozen grids (:meth:`OccupancyGrid.freeze`) the evaluator is
        shared: a one-shot merge (``remmerg pair``) otherwise builds the same one
        in each merger and in the acceptance rule. Evaluators never change once
        built, so sharing one gives the same scores.
        """
        if not (a.frozen and b.frozen):
            return self._new_evaluator(a, b)
        key = (id(a), id(b), _grid_key(a), _grid_key(b), self.d_max, self.w_occ,
               self.min_overlap, self.min_overlap_fraction)
        with _SHARED_LOCK:
            hit = _SHARED.get(key)
            if hit is not None and hit[0] is a and hit[1] is b:
                _SHARED.move_to_end(key)
                return hit[2]
        ev = self._new_evaluator(a, b)
        with _SHARED_LOCK:
            _SHARED[key] = (a, b, ev)
            while len(_SHARED) > SHARED_EVALUATORS:
                _SHARED.popitem(last=False)
        return ev

    def _new_evaluator(self, a: OccupancyGrid, b: OccupancyGrid) -> PairEvaluator:
        return PairEvaluator(a, b, d_max=self.d_max, w_occ=self.w_occ, min_overlap=self.min_overlap,
                             min_overlap_fraction=self.min_overlap_fraction)


#: Evaluators kept for pairs of frozen grids (most recent first out last); each
#: entry holds its two grids, so an id is not reused while it is kept.
SHARED_EVALUATORS = 4
_SHARED: OrderedDict[tuple[object, ...], tuple[OccupancyGrid, OccupancyGrid, PairEvaluator]] = \
    OrderedDict()
_SHARED_LOCK = threading.Lock()


def _grid_key(g: OccupancyGrid) -> tuple[object, ...]:
    """What an evaluator depends on besides a frozen grid's cells."""
    return (id(g.logodds), g.lattice, g.occupied_thresh, g.free_thresh)


@dataclass(frozen=True, slots=True)
class Candidate:
    """One proposed transform (b's world frame -> a's) and its EvaLIM evaluation."""

    transform: Rigid2D
    score: float
    s_occ: float = 0.0
    s_free: float = 0.0
    overlap_cells: int = 0
    merger: str = ""

    @classmethod
    def scored(cls, transform: Rigid2D, result: EvalResult, merger: str = "") -> Candidate:
        return cls(transform, result.score, result.s_occ, result.s_free, result.overlap_cells, merger)

    def as_dict(self) -> dict[str, float]:
        """``{"x", "y", "yaw", "score"}`` as in the ``remmerg pair`` output."""
        return {**self.transform.as_dict(), "score": self.score}


@dataclass(frozen=True, slots=True)
class MergeResult:
    """Candidates best first (at most hset); falsy when there are none.

    ``skipped``: the best candidates (at most hset) dropped because they lie on a
    rejected transform of the pair -- not proposed again, but still placements
    that an acceptance rule may count as rivals (:mod:`remmerg.local_merging.acceptance`).
    """

    candidates: tuple[Candidate, ...] = ()
    reason: str = ""
    merger: str = ""
    stats: dict[str, float] = field(default_factory=dict)
    skipped: tuple[Candidate, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.candidates)

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None

    def accepted(self, threshold: float) -> bool:
        return self.best is not None and self.best.score >= threshold


def _is_near(t: Rigid2D, others: Iterable[Rigid2D], dist: float, angle: float) -> bool:
    return any(t.close_to(o, dist=dist, angle=angle) for o in others)


class LocalMerger(ABC):
    """Base of every local merger. Call :meth:`propose`; subclasses override :meth:`_propose`."""

    #: Registry name, e.g. "hough".
    name: str = ""

    def propose(
        self,
        a: OccupancyGrid,
        b: OccupancyGrid,
        rejected: Sequence[Rigid2D] = (),
        options: MergeOptions | None = None,
    ) -> MergeResult:
        """Propose transforms placing ``b`` in ``a``'s frame.

        Parameters
        ----------
        a, b
            The maps (any sizes, resolutions and origins).
        rejected
            Transforms (b -> a) already rejected for this pair; candidates within
            ``options.reject_cells`` cells and ``options.reject_degrees`` of one are
            skipped.
        options
            Shared options; defaults are the thesis's.

        Returns
        -------
        MergeResult
            Best first, at most ``options.hset`` candidates, or a falsy result with
            a reason (no occupied cells, too few straight lines, ...).
        """
        opts = options or MergeOptions()
        for name, g in (("a", a), ("b", b)):
            if not isinstance(g, OccupancyGrid):
                raise MapFormatError(f"map {name} must be an OccupancyGrid, got {type(g).__name__}")
        if a.known_count() == 0 or b.known_count() == 0:
            return MergeResult((), "a map has no known cells", self.name)
        raw = self._propose(a, b, opts)
        if isinstance(raw, MergeResult) and not raw:
            return replace(raw, merger=raw.merger or self.name)
        cands = list(raw.candidates if isinstance(raw, MergeResult) else raw)
        stats = dict(raw.stats) if isinstance(raw, MergeResult) else {}
        dropped = list(raw.skipped) if isinstance(raw, MergeResult) else []
        cell = max(a.resolution, b.resolution)
        rej_d, rej_a = opts.reject_cells * cell, math.radians(opts.reject_degrees)
        kept: list[Candidate] = []
        skipped = 0
        for c in sorted(cands, key=lambda c: -c.score):
            if _is_near(c.transform, rejected, rej_d, rej_a):
                skipped += 1
                dropped.append(c)
                continue
            if _is_near(c.transform, (k.transform for k in kept), cell, math.radians(1.0)):
                continue
            kept.append(c if c.merger else replace(c, merger=self.name))
            if len(kept) >= opts.hset:
                break
        stats["skipped_rejected"] = skipped
        hidden = tuple(sorted(dropped, key=lambda c: -c.score)[:opts.hset])
        if not kept:
            why = "every candidate was rejected before" if skipped else "no candidate found"
            return MergeResult((), why, self.name, stats, hidden)
        return MergeResult(tuple(kept), "", self.name, stats, hidden)

    def proposal_key(self, options: MergeOptions) -> tuple[object, ...]:
        """What :meth:`_propose`'s output depends on besides the two maps.

        Two option sets with equal keys give equal raw proposals for the same maps
        (the rejected list is applied afterwards, by :meth:`propose`), so a cache
        (:class:`remmerg.local_merging.memo.MemoMerger`) may share them. The base
        says every option matters; a merger that ignores some says so.
        """
        return (self.name, *(getattr(options, f.name) for f in fields(options)))

    @abstractmethod
    def _propose(self, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions) -> Sequence[Candidate] | MergeResult:
        """Scored candidates in any order and number, or a falsy MergeResult with a reason."""


_REGISTRY: dict[str, Callable[[], LocalMerger]] = {}


def register_merger(name: str, factory: Callable[[], LocalMerger]) -> None:
    """Make a merger available by name to :func:`get_merger` and the CLI."""
    _REGISTRY[name] = factory


def merger_factory(name: str) -> Callable[[], LocalMerger]:
    """The factory registered as ``name`` (to wrap it and register it back)."""
    _load_builtin()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown merger {name!r}; available: {', '.join(sorted(_REGISTRY))}") from None


def _load_builtin() -> None:
    # Built-in mergers register themselves on import; import lazily so this module
    # stays cheap and free of cycles.
    import importlib

    for mod in ("hough", "features", "correlation", "auto"):
        try:
            importlib.import_module(f"{__package__}.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__package__}.{mod}":
                raise


def available_mergers() -> list[str]:
    """Names of the registered local mergers."""
    _load_builtin()
    return sorted(_REGISTRY)


def get_merger(name: str) -> LocalMerger:
    """A new instance of the merger registered as ``name``."""
    _load_builtin()
    try:
        return _REGISTRY[name]()
    except KeyError:
        raise ValueError(f"unknown merger {name!r}; available: {', '.join(sorted(_REGISTRY))}") from None
