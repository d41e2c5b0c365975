"""Refused merges settled by the fleet: the engine's side of :mod:`.cycles`.

An ambiguous or thin refusal keeps its placements, and an attempt whose best just
missed the threshold keeps its distinct candidates, as :class:`~.cycles.Pending`
evidence between two local maps (:func:`keep_alternatives`,
:func:`keep_near_misses`). After an iteration's attempts, :func:`settle_loops`
reads that evidence through the current trees, finds the loops that exactly one
combination of it closes (:func:`~.cycles.settle`) and accepts each as two ordinary
hypotheses once EvaLIM, the degeneracy test and the rejected list agree on the
current maps (:func:`accept_closure`). Split from :mod:`.engine`, which calls these
with itself; they see it through :class:`SettlingHost`, so imports run one way.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from ..local_merging.acceptance import Verdict, distinct_alternatives, pinned
from ..local_merging.local_merger import MergeResult
from ..maps.grid import UNKNOWN, OccupancyGrid
from ..maps.render import render_global
from ..maps.transform import Rigid2D
from .component_host import ComponentHost
from .cycles import Closure, Pending, item_edges, settle
from .events import Event
from .tree import DELETED, Hypothesis, RejectedList

__all__ = ["SettlingHost", "accept_closure", "keep_alternatives", "keep_near_misses",
           "settle_loops"]


class SettlingHost(ComponentHost, Protocol):
    """What loop settling uses of the engine, beyond what component merging does."""

    rejected: RejectedList
    _alternatives: dict[tuple[str, str], Pending]
    _support: dict[str, str]
    _judged: dict[str, int]
    _grids: dict[str, OccupancyGrid]
    _options: Any
    _settled_on: Any

    def _orient(self, a: str, b: str) -> tuple[str, str]: ...

    def _versions_of(self, *items: str) -> dict[str, int]: ...

    def _known(self, h: Hypothesis) -> int: ...

    def _tolerance(self, item: str) -> tuple[float, float]: ...


def keep_near_misses(eng: SettlingHost, left: str, right: str, res: MergeResult, thr: float,
                      rule: Any) -> None:
    """A best candidate just under the threshold may be the right placement of
    a map whose overlap is noisy or small; its distinct candidates within
    ``2 * ambiguity`` of the threshold are kept as loop evidence (a loop that
    only they close must still pass the threshold where it is accepted)."""
    if not eng.params.settle_cycles or rule.ambiguity <= 0 or res.best is None:
        return
    floor = thr - 2 * rule.ambiguity
    if res.best.score < floor:
        return
    dist, angle = rule.rival_cells * eng._cell(left), math.radians(rule.rival_degrees)
    alts = distinct_alternatives([(c.transform, c.score) for c in res.candidates[1:]],
                                 res.best.transform, res.best.score, floor, dist=dist,
                                 angle=angle)
    p = Pending(eng.tree.leftmost(left), eng.tree.leftmost(right), alts,
                eng.iteration, "under the threshold").oriented()
    eng._alternatives.setdefault(p.key(), p)

def keep_alternatives(eng: SettlingHost, left: str, right: str, verdict: Verdict) -> None:
    """Keep the placements of an ambiguous or thin refusal for :func:`settle_loops`
    (not a degenerate one: slides along one corridor compose into loops)."""
    if not eng.params.settle_cycles or verdict.refusal.startswith("degenerate"):
        return
    placements = verdict.alternatives
    if not placements:
        return
    p = Pending(eng.tree.leftmost(left), eng.tree.leftmost(right), placements,
                eng.iteration, verdict.refusal.split(":")[0]).oriented()
    eng._alternatives[p.key()] = p

def settle_loops(eng: SettlingHost, emit: Callable[[Event], None]) -> None:
    """Accept the loops that the refused placements close (:func:`remmerg.cycles.settle`);
    each accepted loop changes the items, so the loops are found again after it.
    Nothing is looked at again while the evidence, the items and the maps' versions
    are those it last found no loop in."""
    if _inputs(eng) == eng._settled_on:
        return
    for _ in range(len(eng._alternatives)):
        owner: dict[str, str] = {}
        pose: dict[str, Rigid2D] = {}
        for item in eng._top():
            for m, p in eng.tree.map_poses(item).items():
                owner[m], pose[m] = item, p
        eng._alternatives = {k: p for k, p in eng._alternatives.items()
                              if p.left not in owner or owner[p.left] != owner.get(p.right)}
        edges = item_edges(eng._alternatives.values(), owner, pose)
        if len(edges) < 3:
            break
        items = {i for k in edges for i in k}
        centre = {i: _centre(eng._grids[eng.tree.leftmost(i)]) for i in items}
        cell = max(eng._cell(i) for i in items)
        closures = settle(edges, centre, dist=eng.params.cycle_cells * cell,
                          angle=math.radians(eng.params.cycle_degrees))
        if not any(accept_closure(eng, c, emit) for c in closures):
            break
    eng._settled_on = _inputs(eng)


def _inputs(eng: SettlingHost) -> tuple[Any, ...]:
    """What a loop search depends on: the evidence, the top-level items, the maps' versions."""
    top = eng._top()
    return (tuple((k, p.iteration) for k, p in sorted(eng._alternatives.items())), tuple(top),
            tuple(sorted(eng._versions_of(*top).items())))

def accept_closure(eng: SettlingHost, c: Closure, emit: Callable[[Event], None]) -> bool:
    """Accept loop ``c`` as two hypotheses -- its best-scoring pair first, then
    the third item on the two -- if both placements pass EvaLIM, the
    degeneracy test and the rejected list on the current maps."""
    legs = [(c.x, c.y, c.z, c.xy, c.xz), (c.y, c.z, c.x, c.yz, c.xy.inverse()),
            (c.x, c.z, c.y, c.xz, c.xy)]
    scored = sorted(legs, key=lambda g: -eng._evaluator(g[0], g[1]).evaluate(g[3]).score)
    return _accept_legs(eng, *scored[0], c.error, emit)

def _accept_legs(eng: SettlingHost, x: str, y: str, z: str, xy: Rigid2D, xz: Rigid2D, error: float,
                 emit: Callable[[Event], None]) -> bool:
    """Accept ``y`` placed in ``x`` by ``xy``, then ``z`` placed by ``xz`` (in
    ``x``'s frame) on the two."""
    c = Closure(x, y, z, xy, xy.inverse() @ xz, xz, error)
    left, right = eng._orient(c.x, c.y)
    t1 = c.xy if left == c.x else c.xy.inverse()
    tz = c.xz if left == c.x else c.xy.inverse() @ c.xz  # z in left's frame
    thr1 = eng.params.threshold_for(eng.tree.size(left) + eng.tree.size(right))
    r1 = eng._evaluator(left, right).evaluate(t1)
    if r1.score < thr1 or _blocked(eng, left, right, t1):
        return False
    poses = dict(eng.tree.map_poses(left))
    poses.update({m: t1 @ p for m, p in eng.tree.map_poses(right).items()})
    joined = render_global({m: eng._grids[m] for m in poses}, poses)
    zmap = eng.render(c.z)
    n = eng.tree.size(left) + eng.tree.size(right)
    z_left = eng.tree.size(c.z) > n
    a, b, t2 = (zmap, joined, tz.inverse()) if z_left else (joined, zmap, tz)
    thr2 = eng.params.threshold_for(n + eng.tree.size(c.z))
    r2 = eng._options.evaluator(a, b).evaluate(t2)
    rule = eng.params.accept_rule(thr2)
    if r2.score < thr2 or pinned(a, b, t2, rule)[1] or pinned(
            eng.render(left), eng.render(right), t1, rule)[1]:
        return False
    why = (f"closes a loop with {c.z} (misfit {c.error:.2f} m): the only combination "
           f"of the refused placements of {c.x}, {c.y}, {c.z} that does")
    h1 = Hypothesis.make(left, right, t1, r1.score, thr1, cell=eng._cell(left),
                         merger="cycle", versions=eng._versions_of(left, right),
                         created=eng.iteration)
    if _blocked(eng, *((c.z, h1.id) if z_left else (h1.id, c.z)), t2, h1=h1):
        return False
    eng.tree.add(h1)
    l2, r2_ = (c.z, h1.id) if z_left else (h1.id, c.z)
    h2 = Hypothesis.make(l2, r2_, t2, r2.score, thr2, cell=eng._cell(l2), merger="cycle",
                         versions=eng._versions_of(l2, r2_), created=eng.iteration)
    eng.tree.add(h2)
    for h in (h1, h2):
        eng._judged[h.id] = eng._known(h)
        emit(eng._event("accept", left=h.left, right=h.right, hypothesis=h.id,
                         transform=h.transform, score=h.score, threshold=h.threshold,
                         merger=h.merger, reason=f"{why}; score {h.score:.3f} >= "
                                                  f"{h.threshold:.3f}"))
    eng._support[h1.id], eng._support[h2.id] = h2.id, h1.id
    return True

def _blocked(eng: SettlingHost, left: str, right: str, t: Rigid2D, h1: Hypothesis | None = None) -> bool:
    """Whether a *deleted* rejected entry (evidence against) lies at ``t``."""
    if h1 is not None and h1.id in (left, right):
        return False  # a pair with a hypothesis not yet made has no entries
    dist, angle = eng._tolerance(left)
    e = eng.rejected.blocks(left, right, t, dist=dist, angle=angle)
    return e is not None and e.kind == DELETED


def _centre(grid: OccupancyGrid) -> np.ndarray:
    """The centroid of ``grid``'s known cells in its world frame."""
    rows, cols = np.nonzero(grid.states() != UNKNOWN)
    if rows.size == 0:
        return np.zeros(2)
    return np.asarray(grid.lattice.cell_to_world(rows.mean(), cols.mean()), float)
