"""``auto``: several local mergers per pair, candidates pooled, EvaLIM decides.

The thesis's first proposal for further research (6.4): no single local merger
finds every common area (Hough needs straight lines, features need texture,
correlation needs walls), so run several and keep what EvaLIM accepts.

The mergers run cheapest first (by default :data:`DEFAULT_ORDER`, features then
hough, then any merger registered by a user; :data:`DEFAULT_MEMBERS` says how some
are built: hough without its own chamfer polish, since auto sharpens its best).
Each gets the pair's rejected
transforms, so a merger's accepted candidate is one the engine has not refused
before; as soon as one merger's best candidate reaches the threshold the rest
are skipped, and so are they when a merger's own evidence is strong enough to
trust its result below the threshold (:data:`DEFAULT_TRUST`: many feature
inliers) or when two mergers' best candidates agree; otherwise every merger
runs and their candidates are pooled. The pooled best is then sharpened by
full-resolution wall-field correlation (:func:`sharpen_best`: EvaLIM is flat
within d_max cells, walls on walls are not). The base class then drops
rejected and duplicate candidates and keeps the best ``hset``. Each
:class:`~remmerg.local_merging.local_merger.Candidate` keeps the name of the merger that produced
it in ``merger``; ``MergeResult.stats`` holds each merger's time and the index
(in the order run) of the merger of the best candidate.

``options.time_budget`` bounds the whole: no further merger starts once it is
spent (the first always runs), and each merger gets what is left.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .correlation import sharpen_kept
from .hough import HoughMerger, HoughParams
from .local_merger import (
    Candidate,
    LocalMerger,
    MergeOptions,
    MergeResult,
    available_mergers,
    get_merger,
    register_merger,
)
from .views import pair_views

__all__ = ["AutoMerger", "DEFAULT_MEMBERS", "DEFAULT_ORDER", "sharpen_best"]

#: Cheapest first (``tools/bench mergers``, docs/bench/mergers.md): with its
#: correlation sharpening, features first also found more pairs than hough first.
DEFAULT_ORDER = ("features", "hough")

def _unpolished_hough() -> LocalMerger:
    return HoughMerger(HoughParams(refine_iterations=0))


#: How auto builds some of its members (others: ``get_merger(name)``). Hough runs
#: without its own chamfer polish of every candidate: auto sharpens the pooled
#: best anyway (:func:`sharpen_best`), and the polish was a third of Hough's time.
#: On the fleet pairs of docs/bench/mergers.md (round 4) auto placed the same or
#: one more pair with one false accept fewer, at 20-28 % less CPU time.
DEFAULT_MEMBERS: dict[str, Callable[[], LocalMerger]] = {"hough": _unpolished_hough}

#: Built-in mergers that a default ``auto`` does not run: after features and
#: hough, correlation placed no further pair on the benchmark fleets and cost
#: 30 ms CPU per pair (``AutoMerger(order=(...))`` still runs it).
NOT_BY_DEFAULT = frozenset({"correlation"})

#: Two mergers whose best candidates place b's known centre within this many cells
#: and degrees of each other agree; agreement ends the search.
AGREE_CELLS = 3.0
AGREE_DEGREES = 2.0

#: A merger whose result has ``stats[key] >= value`` is trusted even below the
#: threshold, and the rest are skipped: in the benchmark every pair with >= 20
#: feature RANSAC inliers had its best feature candidate right (39 of 39), so
#: other mergers could only add time and wrong candidates there.
DEFAULT_TRUST: dict[str, tuple[str, float]] = {"features": ("inliers", 20.0)}

#: The pooled best is sharpened by full-resolution wall-field correlation; the
#: sharpened pose replaces it unless its EvaLIM is lower by more than this.
DEFAULT_SHARPEN_MARGIN = 0.03
#: Best candidates below this EvaLIM are not sharpened (no merge either way),
#: nor those at or above the ceiling: under 0.5% of cells disagree, nothing is
#: left to fix, and on large maps sharpening costs almost as much as features.
SHARPEN_FLOOR = 0.85
SHARPEN_CEILING = 0.995
#: Sharpening correlates a window of at most this many cells around the
#: overlap (as features and correlation go to full resolution up to 400 cells):
#: on the dev fleets as accurate as the whole maps, and bounded on large ones.
SHARPEN_WINDOW = 400


def sharpen_best(a: OccupancyGrid, b: OccupancyGrid, pool: Sequence[Candidate],
                 options: MergeOptions, margin: float = DEFAULT_SHARPEN_MARGIN,
                 floor: float = SHARPEN_FLOOR, ceiling: float = SHARPEN_CEILING
                 ) -> list[Candidate]:
    """``pool`` with its best candidate moved to the best full-resolution wall-field
    correlation nearby (:func:`remmerg.local_merging.correlation.sharpen`).

    EvaLIM is flat within about d_max cells and, on drifted maps, often peaks a
    few cells off the truth; the wall fields' correlation puts walls on walls to
    a fraction of a cell. The sharpened pose replaces the best unless its EvaLIM
    is lower by more than ``margin`` (EvaLIM still decides acceptance, on the
    sharpened pose's own score). A best below ``floor`` (refused either way) or
    at or above ``ceiling`` (walls already agree) is left alone.

    Returns
    -------
    list
        The candidates, the best one replaced (same merger name) or not.
    """
    out = list(pool)
    if not out:
        return out
    i = max(range(len(out)), key=lambda k: out[k].score)
    best = out[i]
    if not floor <= best.score < ceiling:
        return out
    views = pair_views(a, b)
    if views is None:
        return out
    out[i] = sharpen_kept(*views, best, options.evaluator(a, b).evaluate, margin, best.merger,
                          window=SHARPEN_WINDOW)
    return out


class AutoMerger(LocalMerger):
    """Run several registered mergers on a pair and pool their candidates.

    Parameters
    ----------
    order
        Names of the mergers to run, in order; None: :data:`DEFAULT_ORDER`
        (those registered), then any other registered merger by name except
        :data:`NOT_BY_DEFAULT`.
    stop_at_threshold
        Skip the remaining mergers once one returns a candidate at or above
        ``options.threshold``, or a result it trusts (False: always run them all).
    trust
        ``{merger: (stats key, value)}``: a result of that merger with
        ``stats[key] >= value`` ends the search too; None: :data:`DEFAULT_TRUST`,
        ``{}``: trust only the threshold.
    sharpen_margin
        The pooled best is sharpened (:func:`sharpen_best`) and the sharpened pose
        kept unless its EvaLIM is lower by more than this; None: no sharpening.
    members
        ``{name: factory}`` for members built otherwise than by ``get_merger(name)``;
        None: :data:`DEFAULT_MEMBERS`, ``{}``: every member as registered.
    """

    name = "auto"

    def __init__(self, order: Sequence[str] | None = None, *, stop_at_threshold: bool = True,
                 trust: Mapping[str, tuple[str, float]] | None = None,
                 sharpen_margin: float | None = DEFAULT_SHARPEN_MARGIN,
                 members: Mapping[str, Callable[[], LocalMerger]] | None = None) -> None:
        self.order = tuple(order) if order is not None else None
        self.members = dict(DEFAULT_MEMBERS if members is None else members)
        self.stop_at_threshold = stop_at_threshold
        self.trust = dict(DEFAULT_TRUST if trust is None else trust)
        self.sharpen_margin = sharpen_margin
        self._rejected: tuple[Rigid2D, ...] = ()

    def mergers(self) -> list[str]:
        """The names this instance runs, in order."""
        known = [n for n in available_mergers() if n != self.name]
        if self.order is not None:
            missing = [n for n in self.order if n not in known]
            if missing:
                raise ValueError(f"unknown merger(s) {', '.join(missing)}; available: "
                                 f"{', '.join(known)}")
            return list(self.order)
        return [n for n in DEFAULT_ORDER if n in known] + \
            sorted(n for n in known if n not in DEFAULT_ORDER and n not in NOT_BY_DEFAULT)

    @staticmethod
    def _agree(b: OccupancyGrid, c1: Candidate, c2: Candidate) -> bool:
        """Both place b's known centre within AGREE_CELLS cells and AGREE_DEGREES."""
        bb = b.known_bbox()
        if bb is None:
            return False
        centre = b.lattice.cell_to_world(bb[0] + bb[2] / 2, bb[1] + bb[3] / 2)
        moved = float(np.hypot(*(c1.transform.apply(centre) - c2.transform.apply(centre))))
        return moved <= AGREE_CELLS * b.resolution and \
            c1.transform.distance(c2.transform)[1] <= math.radians(AGREE_DEGREES)

    def _trusted(self, res: MergeResult) -> bool:
        key, value = self.trust.get(res.merger, ("", math.inf))
        return res.stats.get(key, -math.inf) >= value

    def propose(self, a: OccupancyGrid, b: OccupancyGrid, rejected: Sequence[Rigid2D] = (),
                options: MergeOptions | None = None) -> MergeResult:
        """As :meth:`LocalMerger.propose`; the rejected transforms also reach every merger."""
        # The base class hands _propose no rejected list; each merger must see it so
        # that the early stop never trusts a candidate the engine refused before.
        self._rejected = tuple(rejected)
        try:
            return super().propose(a, b, rejected, options)
        finally:
            self._rejected = ()

    def _settle(self, a: OccupancyGrid, b: OccupancyGrid, pool: list[Candidate],
                options: MergeOptions, run: _Run) -> list[Candidate]:
        """``pool`` with its best sharpened (:func:`sharpen_best`), once per candidate
        and never for a merger that sharpened its own result."""
        if self.sharpen_margin is None or not pool:
            return pool
        best = max(pool, key=lambda c: c.score)
        if best.merger in run.sharpened or any(best is c for c in run.settled):
            return pool
        t0 = time.perf_counter()
        out = sharpen_best(a, b, pool, options, self.sharpen_margin)
        run.stats["time_sharpen"] = run.stats.get("time_sharpen", 0.0) + time.perf_counter() - t0
        run.settled += [best] + [c for c in out if not any(c is o for o in pool)]
        return out

    def _stop(self, a: OccupancyGrid, b: OccupancyGrid, res: MergeResult, pool: list[Candidate],
              tops: list[Candidate], options: MergeOptions, run: _Run
              ) -> tuple[bool, list[Candidate]]:
        """Whether ``res`` (just pooled) ends the search, and the pool (its best
        sharpened when the decision needed it); ``tops`` gets ``res``'s best."""
        if not self.stop_at_threshold or res.best is None:
            return False, pool
        if any(self._agree(b, res.best, c) for c in tops):
            return True, pool
        tops.append(res.best)
        if res.accepted(options.threshold):
            # Stop on the pose auto will return: a best that sharpening drops
            # below the threshold leaves the decision to the next merger.
            pool = self._settle(a, b, pool, options, run)
            if max(c.score for c in pool) >= options.threshold:
                return True, pool
        return self._trusted(res), pool

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions) -> list[Candidate] | MergeResult:
        names = self.mergers()
        if not names:
            return MergeResult((), "no local merger is registered", self.name)
        start = time.perf_counter()
        run = _Run()
        pool: list[Candidate] = []
        hidden: list[Candidate] = []  # members' candidates dropped as rejected
        tops: list[Candidate] = []  # best candidate of each merger run so far
        for i, name in enumerate(names):
            left = None if options.time_budget is None else \
                options.time_budget - (time.perf_counter() - start)
            if left is not None and left <= 0 and i > 0:
                run.reasons.append(f"{name}: skipped, time budget spent")
                break
            t0 = time.perf_counter()
            member = self.members[name]() if name in self.members else get_merger(name)
            res = member.propose(a, b, self._rejected, replace(options, time_budget=left))
            run.stats[f"time_{name}"] = time.perf_counter() - t0
            run.stats["ran"] = float(i + 1)
            hidden.extend(res.skipped)
            if not res:
                run.reasons.append(f"{name}: {res.reason}")
                continue
            pool.extend(c if c.merger else replace(c, merger=name) for c in res.candidates)
            if res.stats.get("sharpened", 0.0) >= 1.0:
                run.sharpened.add(name)
            stop, pool = self._stop(a, b, res, pool, tops, options, run)
            if stop:
                break
        if not pool:
            return MergeResult((), "; ".join(run.reasons), self.name, run.stats, tuple(hidden))
        pool = self._settle(a, b, pool, options, run)
        best = max(pool, key=lambda c: c.score)
        run.stats["best_index"] = float(names.index(best.merger)) if best.merger in names else -1.0
        return MergeResult(tuple(pool), "", self.name, run.stats, tuple(hidden))


@dataclass
class _Run:
    """What one proposal has done so far."""

    stats: dict[str, float] = field(default_factory=dict)
    reasons: list[str] = field(default_factory=list)
    #: Mergers that sharpened their own candidates.
    sharpened: set[str] = field(default_factory=set)
    #: Candidates already sharpened by auto (or kept after trying).
    settled: list[Candidate] = field(default_factory=list)


register_merger("auto", AutoMerger)
