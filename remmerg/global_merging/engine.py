"""The ReMMerg global merging loop (thesis 3.2), reversible by construction.

One :meth:`Engine.iterate` is one iteration of the thesis's loop:

1. take in the new local map versions given to :meth:`Engine.update_map`;
2. re-evaluate every hypothesis whose maps changed, bottom-up, each between the
   rendered maps of its two components; one below its threshold is deleted by
   the scenarios of thesis 3.2.2 (:meth:`remmerg.tree.HypothesisTree.delete`);
3. make ``s = t_max / t_lok`` merge attempts, clamped to ``[n - 1, C(n, 2)]``
   (``n - 1`` without a time budget, as in the thesis's experiments), choosing
   pairs of top-level items one at a time, least attempted first;
4. accept the best candidate at or above the threshold, else reject it -- unless
   an acceptance guard refuses it (ambiguous rival, thin overlap; see
   :class:`~remmerg.engine_params.EngineParams`), which is not a rejection.

What the rejected list blocks, and for how long
-----------------------------------------------
An entry is a pair of items and a transform. It keeps the local merger from
proposing that transform (within ``reject_cells`` cells / ``reject_degrees``) for
that pair again, for as long as both items exist (scenario 3 drops it when a
component is deleted). Two kinds differ in how long the evidence holds:

* ``deleted`` -- a hypothesis that was accepted and then contradicted by newer map
  data. That is evidence against the transform; the entry blocks for good.
* ``proposal`` -- the best candidate of an attempt scored below the threshold. On
  early, incomplete maps that can be a correct transform with too little overlap,
  so it blocks only while the data still says no: when the pair is attempted
  again on newer map versions, each such entry is re-scored on the current maps,
  and released (event ``release``) if it now reaches its threshold, so the
  merger may propose it again. A proposal entry is never re-scored on the same
  map versions, so a known-wrong merge is never re-proposed on the data that
  rejected it.

An attempt whose inputs (the two items and their maps' versions) did not change
since its last attempt is skipped without cost, so a finished fleet costs nothing.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import Any

from ..errors import WireFormatError
from ..local_merging.acceptance import (
    Verdict,
    judge,
    known_area,
)
from ..local_merging.evalim import EvalResult, PairEvaluator
from ..local_merging.local_merger import Candidate, LocalMerger, MergeResult, get_merger
from ..local_merging.refinement import refine
from ..maps.grid import OccupancyGrid
from ..maps.render import render_global
from ..maps.transform import Rigid2D
from .components import attempt_component, next_component, tiebreak
from .cycles import Pending
from .engine_params import EngineParams, merge_count
from .events import Event
from .parts import attempt_part, next_part
from .proposer import LocalProposer, Proposer, planned_rechecks, planned_requests
from .settling import keep_alternatives, keep_near_misses, settle_loops
from .tree import (
    DELETED,
    PROPOSAL,
    Hypothesis,
    HypothesisTree,
    MergeHistory,
    RejectedList,
)

__all__ = ["Engine", "EngineParams", "Event", "STATE_SCHEMA", "merge_count"]

#: Schema number of :meth:`Engine.to_state`; loading refuses any other.
STATE_SCHEMA = 1


class Engine:
    """The ReMMerg engine: hypothesis tree, rejected list and merge history over
    the local maps given to :meth:`update_map`.

    Parameters
    ----------
    params
        Engine parameters; defaults are the thesis's.
    merger
        The local merger; default ``get_merger(params.merger)``.
    """

    def __init__(self, params: EngineParams | None = None, merger: LocalMerger | None = None) -> None:
        self.params = params or EngineParams()
        self.merger = merger if merger is not None else get_merger(self.params.merger)
        self.tree = HypothesisTree()
        self.rejected = RejectedList()
        self.history = MergeHistory()
        self.iteration = 0
        #: Running mean (exponential, alpha 0.2) of one local merge's time, seconds.
        self.t_lok: float | None = None
        self.log: deque[Event] = deque(maxlen=self.params.log_size)
        self._options = self.params.merge_options()
        self._grids: dict[str, OccupancyGrid] = {}
        self._versions: dict[str, int] = {}
        self._pending: list[Event] = []
        self._renders: dict[str, tuple[tuple[tuple[str, int], ...], OccupancyGrid]] = {}
        #: Known cells of each hypothesis's two sides when the rule last judged it.
        self._judged: dict[str, int] = {}
        #: Refused placements of local-map pairs, kept for the fleet to settle
        #: (:mod:`remmerg.cycles`), by (left, right) map ids in name order.
        self._alternatives: dict[tuple[str, str], Pending] = {}
        #: Hypotheses accepted by a closed loop -> the loop's other hypothesis.
        self._support: dict[str, str] = {}
        #: Hypotheses accepted through a pair of their maps (:mod:`.parts`) -> that
        #: pair (the map in the left item, the map in the right one).
        self._through: dict[str, tuple[str, str]] = {}
        #: What :func:`~.settling.settle_loops` last found no loop in (not persisted).
        self._settled_on: Any = None
        #: Where attempts' local merges are computed (:mod:`remmerg.global_merging.proposer`).
        self.proposer: Proposer = LocalProposer()
        self._opinions: dict[str, LocalMerger] = {}

    # -- maps ---------------------------------------------------------------
    def update_map(self, map_id: str, grid: OccupancyGrid, version: int) -> bool:
        """Give the engine a version of a local map; used at the next iteration.

        A version not newer than the one held is ignored (False), except that a
        map restored from a state without its cells accepts its recorded version.
        """
        if not isinstance(grid, OccupancyGrid):
            raise TypeError(f"map {map_id!r}: expected an OccupancyGrid, got {type(grid).__name__}")
        version = int(version)
        old = self._versions.get(map_id)
        if old is not None and (version < old or (version == old and map_id in self._grids)):
            return False
        is_new = self.tree.add_map(map_id)
        self._grids[map_id] = grid
        if old != version:
            self._versions[map_id] = version
            why = "new map" if is_new else f"version {old} -> {version}"
            self._pending.append(Event("map", self.iteration + 1, left=map_id,
                                       reason=f"{why}, {grid.known_count()} known cells"))
        return True

    def map_versions(self) -> dict[str, int]:
        """The version of every local map the engine knows."""
        return dict(self._versions)

    @property
    def grids(self) -> dict[str, OccupancyGrid]:
        """The local maps held (read-only use)."""
        return self._grids

    def held_bytes(self) -> dict[str, int]:
        """Bytes of map cells the engine holds: its local maps, and the rendered maps of
        hypotheses it keeps for the next iteration (one per live hypothesis; together
        ~2.4x the local maps at 64 robots). The rest of its state is small."""
        return {"maps": sum(g.logodds.nbytes for g in self._grids.values()),
                "renders": sum(g.logodds.nbytes for _, g in self._renders.values())}

    def missing_maps(self) -> list[str]:
        """Maps known from a restored state whose cells have not been given yet."""
        return [m for m in self.tree.maps if m not in self._grids]

    # -- the iteration --------------------------------------------------------
    def iterate(self, t_max: float | None = None, *,
                progress: Callable[[list[Event]], None] | None = None,
                should_stop: Callable[[], bool] | None = None) -> list[Event]:
        """Run one ReMMerg iteration; returns the events of the merge log.

        ``t_max`` (seconds) overrides ``params.t_max`` for this iteration.
        ``progress``, if given, is called with the iteration's events so far after
        the re-evaluation step and after every accepted merge, so a caller (the
        merger node) can publish the tree while a long iteration runs; the
        engine's decisions do not depend on it. ``should_stop``, if given, is asked
        before each re-judging (``recheck_guard``), after the re-evaluation and
        after every merge attempt; when it returns True the iteration ends there
        (the remaining attempts wait for the next one, a re-judging for the
        hypothesis's next re-evaluation), so a caller can take in new maps without
        waiting for a long iteration.
        """
        self.iteration += 1
        events, self._pending = self._pending, []
        emit = events.append
        self._reevaluate(emit, should_stop)
        if progress is not None:
            progress(events)
        n = len(self._top())
        budget = self.params.t_max if t_max is None else t_max
        s = merge_count(n, budget, self.t_lok)
        attempts = 0
        done = s <= 0 or (should_stop is not None and should_stop())
        if not done:
            # no plan for an iteration that ends here: rendering and hashing its
            # requests would cost the merger what its workers then compute for nothing
            self._prefetch(s)
        while not done:
            before = len(self.tree.hypotheses)
            pair = self._next_pair()
            if pair is not None:
                self._attempt(*pair, emit)
            elif self.params.component_merging and (comp := self._next_component()) is not None:
                self._attempt_component(*comp, emit)
            elif self.params.part_merging and (part := next_part(self)) is not None:
                attempt_part(self, *part, emit)
            else:
                break
            attempts += 1
            if len(self.tree.hypotheses) > before:
                self._prefetch(s - attempts)  # the items changed: plan again
                if progress is not None:
                    progress(events)
            done = attempts >= s or (should_stop is not None and should_stop())
        if self.params.settle_cycles and self._alternatives and not (
                should_stop is not None and should_stop()):
            before = len(self.tree.hypotheses)
            self._settle(emit)
            if progress is not None and len(self.tree.hypotheses) > before:
                progress(events)
        live = set(self.tree.hypotheses)
        self._renders = {k: v for k, v in self._renders.items() if k in live}
        self.log.extend(events)
        return events

    def _prefetch(self, count: int) -> None:
        """Tell the proposer the next ``count`` attempts (only if it has workers)."""
        if count > 0 and self.proposer.capacity() > 0:
            self.proposer.prefetch(planned_requests(self, count))

    def _top(self) -> list[str]:
        return [it for it in self.tree.top_level() if self._available(it)]

    def _available(self, item: str) -> bool:
        return all(m in self._grids for m in self.tree.leaves(item))

    def _versions_of(self, *items: str) -> dict[str, int]:
        return {m: self._versions[m] for it in items for m in self.tree.leaves(it)}

    def _signature(self, *items: str) -> str:
        body = repr((items, sorted(self._versions_of(*items).items())))
        return hashlib.sha1(body.encode()).hexdigest()[:16]

    def _cell(self, item: str) -> float:
        return self._grids[self.tree.leftmost(item)].resolution

    def render(self, item: str) -> OccupancyGrid:
        """The map of ``item`` (a local map, or a hypothesis rendered from its
        leaves) in its frame (its leftmost map's world frame)."""
        if self.tree.is_map(item):
            return self._grids[item]
        sig = tuple(sorted(self._versions_of(item).items()))
        hit = self._renders.get(item)
        if hit is not None and hit[0] == sig:
            return hit[1]
        poses = self.tree.map_poses(item)
        grid = render_global({m: self._grids[m] for m in poses}, poses)
        self._renders[item] = (sig, grid)
        return grid

    def _evaluator(self, left: str, right: str) -> PairEvaluator:
        return self._options.evaluator(self.render(left), self.render(right))

    def _event(self, kind: str, **kw: Any) -> Event:
        return Event(kind, self.iteration, **kw)

    # -- step 2: re-evaluation and deletion -----------------------------------
    def _reevaluate(self, emit: Callable[[Event], None],
                    should_stop: Callable[[], bool] | None = None) -> None:
        scored = self._plan_rechecks() if self.proposer.capacity() > 0 else {}
        for hid in self.tree.bottom_up():
            if hid not in self.tree.hypotheses or not self._available(hid):
                continue
            h = self.tree.get(hid)
            versions = self._versions_of(hid)
            if versions == h.versions:
                continue
            hit = scored.get(hid)
            if hit is not None and hit[0] is self.render(h.left) and \
                    hit[1] is self.render(h.right) and hit[2] == h.transform:
                r = hit[3]  # scored on these very renders when the re-checks were planned
                evaluator = None
            else:
                evaluator = self._evaluator(h.left, h.right)
                r = evaluator.evaluate(h.transform)
            if r.score < h.threshold - self.params.keep_margin and self.params.recheck_refine:
                r = self._retune(h, evaluator or self._evaluator(h.left, h.right))
            if r.score < h.threshold - self.params.keep_margin and self._may_hold(h, r) and \
                    should_stop is not None and should_stop():
                continue  # judging it costs a local merge: due again next iteration
            h.score, h.versions = r.score, versions
            kw = dict(left=h.left, right=h.right, hypothesis=hid, transform=h.transform,
                      score=r.score, threshold=h.threshold, merger=h.merger)
            if r.score >= h.threshold - self.params.keep_margin:
                # Re-judging costs a local merge: when the caller wants the
                # iteration over, it waits for the next re-evaluation (still due).
                stop = should_stop is not None and should_stop()
                refusal = "" if stop else self._rejudge(h, r)
                if refusal:
                    self._delete(hid, f"refused on new map data: {refusal}", emit, kind=PROPOSAL)
                    continue
                emit(self._event("evaluate", reason="holds on new map data", **kw))
                continue
            if self._still_decisive(h, r):
                kw.update(threshold=h.threshold, score=h.score)
                emit(self._event("evaluate", reason="holds on new map data: decisive under "
                                 "the threshold", **kw))
                continue
            why = f"score {r.score:.3f} < threshold {h.threshold:.3f} on new map data"
            why += f" ({r.reason})" if r.reason else ""
            if self.params.release_decayed and hid not in self._support and \
                    0.0 < self.params.decisive_floor <= r.score:
                # Under the bar but still fitting: not contradicted. A right merge of
                # noisy maps wobbles around the threshold as they grow; a deleted
                # entry would bar its placement for good. (A loop-closed one had the
                # loop as its evidence, which the new data undid.)
                self._delete(hid, why + "; still over the decisive floor: kept as a proposal",
                             emit, kind=PROPOSAL)
                continue
            self._delete(hid, why, emit)

    def _plan_rechecks(self) -> dict[str, tuple[OccupancyGrid, OccupancyGrid, Rigid2D, EvalResult]]:
        """Score every hypothesis whose maps changed, on the current renders, and
        hand the proposer the local merges of the re-judging due among those that
        pass (:func:`~.proposer.planned_rechecks`): workers compute them while this
        re-evaluation runs. Returns the scores (with the renders and transform they
        are for), which the re-evaluation uses while those are unchanged, so nothing
        is scored twice and nothing is decided differently."""
        scored, due = {}, []
        for hid in self.tree.bottom_up():
            h = self.tree.get(hid)
            if not self._available(hid) or self._versions_of(hid) == h.versions:
                continue
            a, b = self.render(h.left), self.render(h.right)
            r = self._options.evaluator(a, b).evaluate(h.transform)
            scored[hid] = (a, b, h.transform, r)
            if r.score >= h.threshold - self.params.keep_margin:
                due.append((h, r.score))
        if due and (planned := planned_rechecks(self, due)):
            self.proposer.prefetch(planned)
        return scored

    def _retune(self, h: Hypothesis, evaluator: PairEvaluator) -> EvalResult:
        """Before deleting ``h``, hill-climb its transform a little (at most ~4 cells
        and ~2 degrees): grown maps move a right merge by the robots' drift, and a
        wobble under the threshold must not block a right transform for good. A
        refined transform that passes replaces ``h``'s (the id stays)."""
        t, r = refine(evaluator.evaluate, h.transform, self._cell(h.left),
                      steps=((1.0, 0.5), (0.5, 0.25)), max_moves=3)
        if r.score >= h.threshold - self.params.keep_margin:
            h.transform = t
            for item in [h.id, *self.tree.ancestors(h.id)]:
                self._renders.pop(item, None)
        return r

    def _recheck_due(self, h: Hypothesis, score: float) -> tuple[int, bool] | None:
        """None if ``h``, scoring ``score``, is not re-judged at all; else its items'
        known cells now and whether they grew by ``recheck_guard`` since it was last
        judged (then it is re-judged). Reads only."""
        grow = self.params.recheck_guard
        if grow <= 0 or score < h.threshold or h.id in self._support:
            # A loop-closed hypothesis was accepted *because* its pair alone is
            # ambiguous; the loop, not the pair, is its evidence.
            return None
        known = self._known(h)
        return known, known >= (1.0 + grow) * self._judged.get(h.id, known)

    def _recheck_inputs(self, h: Hypothesis) -> tuple[OccupancyGrid, OccupancyGrid, list[Rigid2D]]:
        """What re-judging ``h`` proposes on: the renders of the pair it is judged on
        (:meth:`_judged_pair`) and that pair's rejected transforms."""
        left, right, _ = self._judged_pair(h)
        return self._rejected_inputs(left, right)

    def _judged_pair(self, h: Hypothesis) -> tuple[str, str, Rigid2D]:
        """(left, right, transform) that re-judging ``h`` judges: its items, or, for
        a hypothesis accepted through a pair of its maps (:mod:`.parts`), that pair
        and the maps' placement the hypothesis implies (its evidence)."""
        through = self._through.get(h.id)
        if through is not None:
            p, q = through
            pl, pr = self.tree.map_poses(h.left).get(p), self.tree.map_poses(h.right).get(q)
            if pl is not None and pr is not None:
                return p, q, pl.inverse() @ h.transform @ pr
        return h.left, h.right, h.transform

    def _opinion(self, name: str, a: OccupancyGrid, b: OccupancyGrid, rejected: Any,
                 options: Any) -> MergeResult:
        """A second opinion of the rule (``rival_mergers``), through the proposer."""
        merger = self._opinions.get(name) or self._opinions.setdefault(name, get_merger(name))
        return self.proposer.propose(merger, a, b, rejected, options or self._options)

    def _known(self, h: Hypothesis) -> int:
        return self.render(h.left).known_count() + self.render(h.right).known_count()

    def _rejudge(self, h: Hypothesis, r: EvalResult) -> str:
        """The acceptance rule's refusal of ``h`` on grown maps ("" if it holds, or
        if its maps have not grown by ``recheck_guard`` since it was last judged)."""
        due = self._recheck_due(h, h.score)
        if due is None:
            return ""
        known, grown = due
        if not grown:
            self._judged.setdefault(h.id, known)
            return ""
        self._judged[h.id] = known
        return self._judge_again(h, r)[0]

    def _still_decisive(self, h: Hypothesis, r: EvalResult) -> bool:
        """Whether ``h``, fallen under its threshold on new map data to ``r``, still
        passes the acceptance rule as a decisive best under the threshold (thesis
        threshold for a merge of its size; docs/merge.md point 6): the rule that
        would accept it now keeps it. It then holds the rule's floor as its threshold
        and, like every decisive hypothesis, must stay decisive when re-judged."""
        if not self._may_hold(h, r):
            return False
        r = self._evaluator(h.left, h.right).evaluate(h.transform)  # a retune may have moved off it
        if not self._may_hold(h, r):
            return False
        refusal, verdict = self._judge_again(h, r)
        if refusal or not verdict.accepted:
            return False
        h.score, h.threshold = r.score, min(h.threshold, verdict.threshold)
        self._judged[h.id] = self._known(h)
        return True

    def _may_hold(self, h: Hypothesis, r: EvalResult) -> bool:
        """Whether ``h``, fallen to ``r`` under its threshold, is judged by the rule
        as a decisive best before it is deleted (:meth:`_still_decisive`)."""
        thr = self.params.threshold_for(self.tree.size(h.left) + self.tree.size(h.right))
        return (self.params.hold_decisive and h.id not in self._support
                and h.id not in self._through
                and self.params.accept_rule(thr).decides_below(r.score))

    def _judge_again(self, h: Hypothesis, r: EvalResult) -> tuple[str, Verdict]:
        """``h``, scoring ``r`` on its items' current renders, judged by the
        acceptance rule on the current maps (a fresh local merge of the pair it is
        judged on beside its own placement): (refusal or "", the verdict).

        A hypothesis accepted through a pair of its maps (:mod:`.parts`) that the
        pair no longer carries still holds if the rule now accepts it as a merge
        of its items (``items_hold``): the evidence of any merge of those items."""
        left, right, t = self._judged_pair(h)
        refusal, verdict = self._judge_on(h, left, right, t, r, *self._recheck_inputs(h))
        if refusal and (left, right) != (h.left, h.right) and self.params.items_hold:
            on_items = self._evaluator(h.left, h.right).evaluate(h.transform)
            again, items = self._judge_on(h, h.left, h.right, h.transform, on_items,
                                          *self._rejected_inputs(h.left, h.right))
            if not again and items.accepted:
                return "", items
        return refusal, verdict

    def _rejected_inputs(self, left: str, right: str
                         ) -> tuple[OccupancyGrid, OccupancyGrid, list[Rigid2D]]:
        """The renders of ``left`` and ``right`` and that pair's rejected transforms."""
        rejected = [e.hyp.transform if e.hyp.left == left else e.hyp.transform.inverse()
                    for e in self.rejected.for_pair(left, right)]
        return self.render(left), self.render(right), rejected

    def _judge_on(self, h: Hypothesis, left: str, right: str, t: Rigid2D, r: EvalResult,
                  a: OccupancyGrid, b: OccupancyGrid,
                  rejected: list[Rigid2D]) -> tuple[str, Verdict]:
        """:meth:`_judge_again` on one pair: ``h``'s items, or the pair of maps it
        was accepted through (placed by ``t``, scoring ``r``)."""
        fresh = self.proposer.propose(self.merger, a, b, rejected, self._options)
        if (left, right) == (h.left, h.right):
            # The rule at the threshold of the items' size (a decisive hypothesis keeps
            # the lower floor as its own threshold, and must stay decisive to hold).
            thr = max(h.threshold, self.params.threshold_for(self.tree.size(left) + self.tree.size(right)))
        else:  # accepted through a pair of maps: that pair is judged as the pair it is
            r = self._evaluator(left, right).evaluate(t)
            thr = self.params.threshold_for(2)
        mine = Candidate(t, r.score, r.s_occ, r.s_free, r.overlap_cells, h.merger)
        rule = self.params.accept_rule(thr)
        verdict = self._judge_among(left, right, a, b, rejected, (mine, *fresh.candidates),
                                    h.merger, rule, fresh.skipped,
                                    min(h.threshold, thr) - rule.ambiguity, self._opinion)
        if mine.score < rule.threshold and not verdict.accepted:
            return verdict.note or "no longer decisive", verdict
        return (verdict.refusal if verdict.refusal.startswith("ambiguous") else ""), verdict

    def _delete(self, hid: str, reason: str, emit: Callable[[Event], None],
                kind: str = DELETED) -> None:
        out = self.tree.delete(hid, self.rejected, iteration=self.iteration, reason=reason,
                               kind=kind)
        for i, h in enumerate(out.deleted):
            why = reason if i == 0 else f"depends on deleted {hid}"
            emit(self._event("delete", left=h.left, right=h.right, hypothesis=h.id,
                             transform=h.transform, score=h.score, threshold=h.threshold,
                             reason=why, merger=h.merger))
        for e in out.dropped:
            emit(self._event("drop", left=e.hyp.left, right=e.hyp.right, hypothesis=e.hyp.id,
                             transform=e.hyp.transform, score=e.hyp.score,
                             reason=f"a component was deleted with {hid}"))
        self.history.prune(h.id for h in out.deleted)
        for h in out.deleted:
            self._judged.pop(h.id, None)
            self._through.pop(h.id, None)
            partner = self._support.pop(h.id, None)
            if partner is not None:
                self._support.pop(partner, None)

    # -- step 3: pair selection ---------------------------------------------
    def _next_pair(self) -> tuple[str, str, str] | None:
        top = self._top()
        best: tuple[tuple[int, int], str, str, str] | None = None
        for i, a in enumerate(top):
            for b in top[i + 1:]:
                sig = self._signature(*sorted((a, b)))
                if self.history.unchanged(a, b, sig):
                    continue
                key = (self.history.count(a, b), tiebreak(self.params.seed, self.iteration, a, b))
                if best is None or key < best[0]:
                    best = (key, a, b, sig)
        return None if best is None else best[1:]

    def _next_component(self) -> tuple[str, str, str, str] | None:
        return next_component(self)

    def _orient(self, a: str, b: str) -> tuple[str, str]:
        """The larger item is the left one (its frame is the merge's frame)."""
        return (b, a) if self.tree.size(b) > self.tree.size(a) else (a, b)

    def _propose(self, left: str, right: str, rejected: list[Rigid2D]) -> Any:
        t0 = time.perf_counter()
        res = self.proposer.propose(self.merger, self.render(left), self.render(right), rejected,
                                    self._options)
        dt = time.perf_counter() - t0
        self.t_lok = dt if self.t_lok is None else 0.8 * self.t_lok + 0.2 * dt
        return res

    def _usable_rejections(self, left: str, right: str, emit: Callable[[Event], None]) -> list[Rigid2D]:
        """Rejected transforms (right -> left) for the pair; re-scores proposal entries
        on newer map versions and releases those that now pass."""
        out = []
        versions = self._versions_of(left, right)
        evaluator: PairEvaluator | None = None
        for e in self.rejected.for_pair(left, right):
            t = e.hyp.transform if e.hyp.left == left else e.hyp.transform.inverse()
            if e.kind == PROPOSAL and self.params.recheck_rejected and e.hyp.versions != versions:
                evaluator = evaluator or self._evaluator(left, right)
                r = evaluator.evaluate(t)
                e.hyp.score, e.hyp.versions = r.score, versions
                if r.score >= e.hyp.threshold:
                    self.rejected.remove(e.hyp.id)
                    emit(self._event("release", left=e.hyp.left, right=e.hyp.right,
                                     hypothesis=e.hyp.id, transform=e.hyp.transform, score=r.score,
                                     threshold=e.hyp.threshold,
                                     reason="a rejected proposal now passes on new map data"))
                    continue
            out.append(t)
        return out

    # -- step 4: attempts and decisions ---------------------------------------
    def _attempt(self, a: str, b: str, sig: str, emit: Callable[[Event], None]) -> bool:
        left, right = self._orient(a, b)
        res, verdict, thr = self._judge_pair(left, right, sig, emit)
        best = res.best
        if best is None or verdict is None:
            return False
        return self._decide(left, right, best.transform, best.score, thr,
                            best.merger or res.merger or self.merger.name, "", emit, verdict)

    def _judge_pair(self, left: str, right: str, sig: str, emit: Callable[[Event], None],
                    note: str = "") -> tuple[MergeResult, Verdict | None, float]:
        """A local merge of ``left`` and ``right`` (``right`` placed in ``left``),
        recorded in the history under ``sig`` and judged by the rule at the
        threshold of their size: (result, verdict or None without a candidate,
        threshold). Near misses under the threshold are kept for loop settling."""
        rejected = self._usable_rejections(left, right, emit)
        res = self._propose(left, right, rejected)
        self.history.record(left, right, sig)
        thr = self.params.threshold_for(self.tree.size(left) + self.tree.size(right))
        best = res.best
        pre = f"{note}: " if note else ""
        emit(self._event("propose", left=left, right=right, transform=best and best.transform,
                         score=best and best.score, threshold=thr, merger=res.merger,
                         reason=f"{pre}{len(res.candidates)} candidates, {len(rejected)} rejected skipped"))
        if best is None:
            emit(self._event("fail", left=left, right=right, threshold=thr, merger=res.merger,
                             reason=pre + (res.reason or "no candidate")))
            return res, None, thr
        rule = self.params.accept_rule(thr)
        extra: list[tuple[Rigid2D, float, int]] = []
        if rule.ambiguity > 0 and (best.score >= thr or rule.decides_below(best.score)):
            extra += self._doubted(left, right, thr - rule.ambiguity, res.skipped)
        if not (best.merger or res.merger):
            res = replace(res, merger=self.merger.name)
        verdict = judge(self.render(left), self.render(right), res, rule, options=self._options,
                        evaluate=self._evaluator(left, right).evaluate, extra=extra,
                        cell=self._cell(left), rejected=rejected,
                        reference_area=self._reference_area(left, right))
        if best.score < thr and not verdict.accepted:
            self._keep_near_misses(left, right, res, thr, rule)
        return res, verdict, thr

    def _judge_items(self, left: str, right: str, carried: list[Candidate], rule: Any
                     ) -> tuple[Verdict, Candidate]:
        """``carried`` (placements of ``right`` in ``left`` scored on their renders,
        at least one) beside a fresh local merge of the two renders, the best of all
        judged by ``rule``: (verdict, that best). Its local merges (the fresh one,
        the second opinions) are made here, not through the proposer: whether they
        are needed depends on a refusal made in the same iteration, so no plan can
        hold them, and the workers' plans stay exactly the requests the engine makes
        of them."""
        a, b, rejected = self._rejected_inputs(left, right)
        fresh = self.merger.propose(a, b, rejected, self._options)
        cands = sorted((*carried, *fresh.candidates), key=lambda c: -c.score)
        verdict = self._judge_among(left, right, a, b, rejected, tuple(cands),
                                    cands[0].merger or self.merger.name, rule, fresh.skipped,
                                    rule.threshold - rule.ambiguity, None)
        return verdict, cands[0]

    def _judge_among(self, left: str, right: str, a: OccupancyGrid, b: OccupancyGrid,
                     rejected: list[Rigid2D], cands: tuple[Candidate, ...], merger: str,
                     rule: Any, skipped: Iterable[Candidate], floor: float,
                     propose: Any) -> Verdict:
        """The rule on ``cands`` (best first) for ``right`` in ``left`` (renders ``a``,
        ``b``), with the pair's held placements scoring at least ``floor`` and the
        merger's ``skipped`` candidates as rivals; second opinions by ``propose``
        (None: computed here)."""
        return judge(a, b, MergeResult(cands, merger=merger), rule, options=self._options,
                     rejected=rejected, propose=propose,
                     reference_area=self._reference_area(left, right),
                     evaluate=self._evaluator(left, right).evaluate, cell=self._cell(left),
                     extra=self._doubted(left, right, floor, skipped))

    def _keep_near_misses(self, left: str, right: str, res: MergeResult, thr: float,
                          rule: Any) -> None:
        keep_near_misses(self, left, right, res, thr, rule)

    def _doubted(self, left: str, right: str, floor: float,
                 skipped: Iterable[Candidate] = ()) -> list[tuple[Rigid2D, float, int]]:
        """Placements of the pair the merger did not offer but that still rival a
        new one: its proposal entries still scoring >= ``floor`` (dropped as
        ambiguous, or just under the threshold; their overlap passed when they were
        made, so it is not counted again -- a huge count), and the candidates it
        skipped as rejected (``skipped``), unless a *deleted* entry -- evidence
        against them -- lies there."""
        out, against = [], []
        for e in self.rejected.for_pair(left, right):
            t = e.hyp.transform if e.hyp.left == left else e.hyp.transform.inverse()
            if e.kind == PROPOSAL and e.hyp.score >= floor:
                out.append((t, e.hyp.score, 1 << 62))
            elif e.kind == DELETED:
                against.append(t)
        dist, angle = self._tolerance(left)
        out += [(c.transform, c.score, c.overlap_cells) for c in skipped
                if not any(c.transform.close_to(t, dist=dist, angle=angle) for t in against)]
        return out

    def _attempt_component(self, x: str, y: str, sub: str, sig: str,
                           emit: Callable[[Event], None]) -> bool:
        return attempt_component(self, x, y, sub, sig, emit)

    def _reference_area(self, left: str, right: str) -> float:
        """The area overlap shares are measured against: on each side its largest
        local map, the smaller of the two (per contributing map, so the share of a
        merge of components does not fall as they grow)."""
        return min(max(known_area(self._grids[m]) for m in self.tree.leaves(item))
                   for item in (left, right))

    # -- settling refused pairs with the fleet (remmerg.global_merging.settling) --
    def _keep_alternatives(self, left: str, right: str, verdict: Verdict) -> None:
        keep_alternatives(self, left, right, verdict)

    def _settle(self, emit: Callable[[Event], None]) -> None:
        settle_loops(self, emit)

    def _tolerance(self, item: str) -> tuple[float, float]:
        return self.params.reject_cells * self._cell(item), math.radians(self.params.reject_degrees)

    def _decide(self, left: str, right: str, transform: Rigid2D, score: float, thr: float,
                merger: str, note: str, emit: Callable[[Event], None],
                verdict: Verdict | None = None) -> bool:
        """Accept, reject, or leave (refused by a guard, or matching a rejection)
        the best candidate of an attempt."""
        if verdict is not None and score >= thr:
            more = verdict.note
            note = f"{note}; {more}" if note and more else (note or more)
            if verdict.refusal:
                emit(self._event("fail", left=left, right=right, transform=transform,
                                 score=score, threshold=thr, merger=merger,
                                 reason=verdict.refusal))
                self._keep_alternatives(left, right, verdict)
                return False
        if verdict is not None and score < thr:
            note = f"{note}; {verdict.note}" if note and verdict.note else (note or verdict.note)
            if verdict.accepted:  # decisive under the threshold: it keeps the rule's floor
                thr = verdict.threshold
        if score <= 0.0:
            # EvaLIM is exactly 0 only when no candidate shared enough known cells:
            # that is no evidence against any transform, so nothing is rejected.
            emit(self._event("fail", left=left, right=right, transform=transform, score=score,
                             threshold=thr, merger=merger,
                             reason="no candidate shares enough known cells (score 0)"))
            return False
        h = Hypothesis.make(left, right, transform, score, thr, cell=self._cell(left),
                            merger=merger, versions=self._versions_of(left, right),
                            created=self.iteration)
        kw = dict(left=left, right=right, hypothesis=h.id, transform=transform, score=score,
                  threshold=thr, merger=merger)
        dist, angle = self._tolerance(left)
        blocker = self.rejected.blocks(left, right, transform, dist=dist, angle=angle)
        if blocker is not None and (blocker.kind == DELETED or score < thr):
            emit(self._event("fail", reason=f"matches rejected {blocker.hyp.id}", **kw))
            return False
        sep = f"{note}; " if note else ""
        if score >= thr:
            if blocker is not None:
                self.rejected.remove(blocker.hyp.id)
            self.tree.add(h)
            self._judged[h.id] = self._known(h)
            emit(self._event("accept", reason=f"{sep}score {score:.3f} >= {thr:.3f}", **kw))
            return True
        why = f"{sep}best candidate {score:.3f} < threshold {thr:.3f}"
        self.rejected.add(h, kind=PROPOSAL, iteration=self.iteration, reason=why)
        emit(self._event("reject", reason=why, **kw))
        self._cap_rejections(left, right, emit)
        return False

    def _cap_rejections(self, left: str, right: str, emit: Callable[[Event], None]) -> None:
        """Keep at most ``max_rejected_per_pair`` proposal entries per pair (oldest go):
        a merger node runs for hours and weak rejections must not pile up."""
        props = [e for e in self.rejected.for_pair(left, right) if e.kind == PROPOSAL]
        for e in props[:max(0, len(props) - self.params.max_rejected_per_pair)]:
            self.rejected.remove(e.hyp.id)
            emit(self._event("drop", left=e.hyp.left, right=e.hyp.right, hypothesis=e.hyp.id,
                             transform=e.hyp.transform, score=e.hyp.score,
                             reason="oldest rejected proposal of the pair beyond the cap"))

    # -- outputs ------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """The ``remmerg merge`` JSON object (CLI_CONTRACT), plus ``iteration``."""
        t = self.tree
        hyps = [{"id": h, "left": t.get(h).left, "right": t.get(h).right,
                 **t.get(h).transform.as_dict(), "score": t.get(h).score,
                 "threshold": t.get(h).threshold, "size": t.size(h), "merger": t.get(h).merger}
                for h in t.bottom_up()]
        rejected = [{"left": e.hyp.left, "right": e.hyp.right, **e.hyp.transform.as_dict(),
                     "score": e.hyp.score, "id": e.hyp.id, "kind": e.kind, "reason": e.reason}
                    for e in self.rejected]
        roots = t.top_level()
        maps: dict[str, dict[str, Any]] = {}
        for root in roots:
            for m, p in t.map_poses(root).items():
                maps[m] = {"root": root, **p.as_dict()}
        return {"hypotheses": hyps, "roots": roots, "rejected": rejected, "maps": maps,
                "largest": max((t.size(r) for r in roots), default=0),
                "iteration": self.iteration}

    # -- state ----------------------------------------------------------------
    def to_state(self) -> dict[str, Any]:
        """Everything but the map cells, as a plain msgpack-able dict."""
        return {"schema": STATE_SCHEMA, "params": self.params.to_dict(),
                "iteration": self.iteration, "t_lok": self.t_lok,
                "map_versions": dict(self._versions), "tree": self.tree.to_dict(),
                "rejected": self.rejected.to_list(), "history": self.history.to_list(),
                "pending": [e.to_dict() for e in self._pending], "judged": dict(self._judged),
                "alternatives": [p.to_dict() for p in self._alternatives.values()],
                "support": dict(self._support),
                "through": {k: list(v) for k, v in self._through.items()},
                "log": [e.to_dict() for e in self.log]}

    @classmethod
    def from_state(cls, state: dict[str, Any], merger: LocalMerger | None = None) -> Engine:
        """Rebuild an engine from :meth:`to_state`; give it the maps again with
        :meth:`update_map` (same versions: nothing is re-evaluated)."""
        if not isinstance(state, dict) or state.get("schema") != STATE_SCHEMA:
            got = state.get("schema") if isinstance(state, dict) else type(state).__name__
            raise WireFormatError(f"engine state schema {got!r}, expected {STATE_SCHEMA}")
        try:
            eng = cls(EngineParams.from_dict(dict(state["params"])), merger)
            eng.iteration = int(state["iteration"])
            eng.t_lok = None if state["t_lok"] is None else float(state["t_lok"])
            eng._versions = {str(k): int(v) for k, v in dict(state["map_versions"]).items()}
            eng.tree = HypothesisTree.from_dict(state["tree"])
            eng.rejected = RejectedList.from_list(state["rejected"])
            eng.history = MergeHistory.from_list(state["history"])
            eng._pending = [Event.from_dict(d) for d in state.get("pending", [])]
            eng._judged = {str(k): int(v) for k, v in dict(state.get("judged", {})).items()}
            alts = [Pending.from_dict(d) for d in state.get("alternatives", [])]
            eng._alternatives = {p.key(): p for p in alts}
            eng._support = {str(k): str(v) for k, v in dict(state.get("support", {})).items()}
            eng._through = {str(k): _map_pair(v) for k, v in dict(state.get("through", {})).items()}
            eng.log.extend(Event.from_dict(d) for d in state.get("log", []))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise WireFormatError(f"malformed engine state: {exc!r}") from exc
        if set(eng.tree.maps) != set(eng._versions):
            raise WireFormatError("malformed engine state: tree maps and map versions differ")
        return eng


def _map_pair(v: Any) -> tuple[str, str]:
    """A persisted pair of map ids (``through``): exactly two strings."""
    if not isinstance(v, (list, tuple)) or len(v) != 2 or not all(isinstance(m, str) for m in v):
        raise ValueError(f"a pair of map ids, got {v!r}")
    return str(v[0]), str(v[1])


def events_text(events: Iterable[Event]) -> str:
    """The merge log as text, one event a line."""
    return "\n".join(e.line() for e in events)
