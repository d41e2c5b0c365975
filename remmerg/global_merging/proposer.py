"""Where the engine's local merges are computed: here, or by workers it is given.

The engine never calls its local merger directly for an attempt: it asks its
:class:`Proposer` (default :class:`LocalProposer`, which calls the merger). Before
an iteration's attempts, and again after each accepted merge (which changes the
items), it hands the proposer the attempts it *plans* to make
(:func:`planned_requests`): the first ``k`` pairs in the engine's own order, with
exactly the maps, rejected transforms and options each attempt will use. A
proposer with workers (``remmerg.node.work_client.RemoteProposer``) sends those
out in parallel, and when the engine then asks for one it answers with the
worker's reply if that reply is for exactly these inputs and checks out, else it
computes the merge itself.

Decisions do not depend on this: a proposal is a pure function of
:meth:`ProposalRequest.key` (the maps' content hashes, the rejected transforms,
the options and the merger's name; every merger is deterministic for fixed
options, ``seed`` included, when ``time_budget`` is None), the engine judges every
result itself, and an attempt whose inputs differ from the plan simply misses the
prefetched reply and is computed here.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import astuple, dataclass
from typing import TYPE_CHECKING, Any

from ..local_merging.local_merger import LocalMerger, MergeOptions, MergeResult
from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .parts import part_order
from .tree import PROPOSAL

if TYPE_CHECKING:
    from .engine import Engine

__all__ = ["LocalProposer", "ProposalRequest", "Proposer", "content_hash", "planned_rechecks",
           "planned_requests"]


def content_hash(grid: OccupancyGrid) -> str:
    """Hex digest of everything a local merger reads of ``grid`` (cells, lattice,
    thresholds): two grids with one hash give every merger the same input."""
    h = hashlib.blake2b(digest_size=20)
    o = grid.origin
    h.update(repr((grid.shape, grid.resolution, o.x, o.y, o.yaw, grid.occupied_thresh,
                   grid.free_thresh)).encode())
    h.update(grid.logodds.astype("<f4", copy=False).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class ProposalRequest:
    """One local merge: ``merger.propose(a, b, rejected, options)``."""

    a: OccupancyGrid
    b: OccupancyGrid
    rejected: tuple[Rigid2D, ...]
    options: MergeOptions
    merger: str
    a_hash: str = ""
    b_hash: str = ""

    @classmethod
    def make(cls, merger: str, a: OccupancyGrid, b: OccupancyGrid, rejected: Sequence[Rigid2D],
             options: MergeOptions) -> ProposalRequest:
        return cls(a, b, tuple(rejected), options, merger, content_hash(a), content_hash(b))

    def key(self) -> tuple[Any, ...]:
        """Everything the proposal depends on (equal keys: equal results)."""
        return (self.merger, self.a_hash, self.b_hash,
                tuple((t.x, t.y, t.yaw) for t in self.rejected), astuple(self.options))


class Proposer:
    """Computes the engine's local merges; this base computes them in-process.

    Subclasses may override :meth:`capacity` (how many other places can compute;
    0: the engine plans nothing), :meth:`prefetch` and :meth:`propose`.
    """

    def capacity(self) -> int:
        """Workers available now (0: nothing is prefetched)."""
        return 0

    def prefetch(self, requests: Sequence[ProposalRequest]) -> None:
        """The attempts the engine plans next, in order (a hint; may be ignored)."""

    def propose(self, merger: LocalMerger, a: OccupancyGrid, b: OccupancyGrid,
                rejected: Sequence[Rigid2D], options: MergeOptions) -> MergeResult:
        """``merger.propose(a, b, rejected, options)``, wherever it is computed."""
        return merger.propose(a, b, rejected, options)


class LocalProposer(Proposer):
    """Every merge on this core (the engine's default)."""


def planned_requests(engine: Engine, count: int) -> list[ProposalRequest]:
    """The next ``count`` attempts ``engine`` will make if none is accepted: its pairs
    in the order of ``Engine._next_pair`` (an attempt only records its own pair in the
    history, so that order is the sorted one), each with its oriented maps, the
    rejected transforms ``Engine._usable_rejections`` will give it (computed without
    releasing anything) and the engine's options; after them, with ``part_merging``,
    the pairs of maps across items the engine tries next (:func:`.parts.part_order`)."""
    top = engine._top()
    keyed = []
    for i, a in enumerate(top):
        for b in top[i + 1:]:
            sig = engine._signature(*sorted((a, b)))
            if engine.history.unchanged(a, b, sig):
                continue
            keyed.append(((engine.history.count(a, b),
                           _tiebreak(engine, a, b)), a, b))
    keyed.sort(key=lambda k: k[0])
    out = []
    for _, a, b in keyed[:max(0, count)]:
        left, right = engine._orient(a, b)
        out.append(ProposalRequest.make(engine.merger.name, engine.render(left),
                                        engine.render(right), _rejections(engine, left, right),
                                        engine._options))
    if len(out) < count and engine.params.part_merging and not engine.params.component_merging:
        # Then the pairs of maps across items (:mod:`.parts`), in the order taken.
        for p, q, *_ in part_order(engine)[:count - len(out)]:
            out.append(ProposalRequest.make(engine.merger.name, engine.render(p),
                                            engine.render(q), _rejections(engine, p, q),
                                            engine._options))
    return out


def planned_rechecks(engine: Engine, passing: Sequence[tuple[Any, float]]) -> list[ProposalRequest]:
    """The local merges of the re-judging the engine's re-evaluation will do
    (``Engine._rejudge``), for ``passing``: (hypothesis, its score on the current
    maps) of those that still hold, bottom-up. A hypothesis is re-judged when its
    two items grew by ``recheck_guard`` known cells since it was last judged: a
    fresh proposal of the engine's merger, and the rule's second opinions
    (``rival_mergers`` other than the hypothesis's own merger), on its items'
    renders. A re-judging that deletes a hypothesis deletes what depends on it, so
    some planned requests may go unused; a retuned transform changes its
    ancestors' renders, so theirs miss and are computed by the engine."""
    p = engine.params
    out = []
    for h, score in passing:
        due = engine._recheck_due(h, score)
        if due is None or not due[1]:
            continue
        a, b, rejected = engine._recheck_inputs(h)
        out.append(ProposalRequest.make(engine.merger.name, a, b, rejected, engine._options))
        if p.ambiguity > 0:
            out += [ProposalRequest.make(name, a, b, rejected, engine._options)
                    for name in p.rival_mergers if name != h.merger]
    return out


def _tiebreak(engine: Engine, a: str, b: str) -> Any:
    from .components import tiebreak

    return tiebreak(engine.params.seed, engine.iteration, a, b)


def _rejections(engine: Engine, left: str, right: str) -> list[Rigid2D]:
    """What ``Engine._usable_rejections`` would return now, without its side effects."""
    out = []
    versions = engine._versions_of(left, right)
    evaluate = None
    for e in engine.rejected.for_pair(left, right):
        t = e.hyp.transform if e.hyp.left == left else e.hyp.transform.inverse()
        if e.kind == PROPOSAL and engine.params.recheck_rejected and e.hyp.versions != versions:
            evaluate = evaluate or engine._evaluator(left, right).evaluate
            if evaluate(t).score >= e.hyp.threshold:
                continue
        out.append(t)
    return out
