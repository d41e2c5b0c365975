"""Merging components through a pair of their maps (session 7, issue 13).

A merge of two components is searched for and judged on their renders, and a
render carries each of its parts' residual drift. Two right merges of two maps
each, scoring 0.978 and 0.995, made components whose right placement scored 0.934
with a rival at 0.820: not decisive, and under the threshold (intel_lab, a dev
fleet); on another dev fleet the search on two components' renders offered only
placements metres off, while pairs of their maps placed each other right
(waterloo_e7_floor5). The evidence a pair of lone maps gives at the start of a
run is still there once the maps sit in components: the rule accepted it then,
and it is the same evidence now. This is the issue's "judge the evidence per
contributing local map" taken literally.

When every pair of top-level items has been attempted on its current data (the
thesis's deadlock) and attempts remain, the engine takes a pair of local maps
``p`` in ``X`` and ``q`` in ``Y`` (two top-level items, at least one of them a
component) that was never attempted on these two maps' versions -- as a lone pair
before they were merged, or through this step -- and makes a local merge of the
two maps alone, judged by the acceptance rule exactly as for two lone maps (the
threshold of two maps, every guard, the second opinion, the probes, the decisive
floor). If the rule accepts it, the placement of ``Y`` in ``X`` follows through the
two maps' poses in their components, and it becomes a hypothesis if, on the two
renders, EvaLIM reaches the lower of the threshold and the decisive floor (the
renders' drift is why the pair decides), no placement of the two items the
rejected list still holds rivals it (the ambiguity guard), and no *deleted* entry
lies there. The hypothesis keeps that lower bar as its threshold; when its maps
grow, its re-judging re-judges the pair ``p``, ``q`` (``Engine._judged_pair``), so
that it stays only while the evidence it was accepted on holds.

A pair the rule refuses -- two placements it cannot tell apart, or a best under
the threshold that is not decisive -- is settled on its items (``items_settle``,
session 10): the pair's placements, carried to the items, are scored on their
renders, where the other maps of both components are evidence too, and judged by
the whole rule beside the items' own candidates. One that wins there *decisively*
(its best distinct rival leaves ``ambiguity_ratio`` times its disagreement, at any
score) is accepted as an ordinary merge of the items. This is the issue's "the
pair's component instead of its single map decides it": in a corridor of identical
bays, a robot's map fits two bays, the component it lies in fits one.

Pure: the engine passes itself through :class:`PartHost`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from ..local_merging.acceptance import Verdict, best_rival, guard, shared_walls
from ..local_merging.local_merger import Candidate, MergeResult
from ..maps.transform import Rigid2D
from .component_host import ComponentHost
from .components import tiebreak
from .events import Event

__all__ = ["PartHost", "attempt_part", "next_part", "part_order"]


class PartHost(ComponentHost, Protocol):
    """What a merge through a pair of maps uses of the engine, beyond component merging."""

    _through: dict[str, tuple[str, str]]

    def _judge_pair(self, left: str, right: str, sig: str, emit: Callable[[Event], None],
                    note: str = "") -> tuple[MergeResult, Verdict | None, float]: ...

    def _doubted(self, left: str, right: str, floor: float,
                 skipped: Any = ()) -> list[tuple[Rigid2D, float, int]]: ...

    def _orient(self, a: str, b: str) -> tuple[str, str]: ...

    def _keep_alternatives(self, left: str, right: str, verdict: Verdict) -> None: ...

    def _judge_items(self, left: str, right: str, carried: list[Candidate], rule: Any
                     ) -> tuple[Verdict, Candidate]: ...


def _untried(eng: ComponentHost) -> list[tuple[tuple[int, int], str, str, str, str, str]]:
    """(key, p, q, X, Y, signature) of every pair of local maps ``p`` in top-level
    ``X`` and ``q`` in top-level ``Y`` (at least one a component) not yet attempted
    on the two maps' current versions; ``key`` orders them least attempted first
    (seeded tie-breaks)."""
    top = eng._top()
    keyed = []
    for i, x in enumerate(top):
        for y in top[i + 1:]:
            if eng.tree.is_map(x) and eng.tree.is_map(y):
                continue  # two lone maps: an ordinary pair, attempted as such
            for p in eng.tree.leaves(x):
                for q in eng.tree.leaves(y):
                    sig = eng._signature(*sorted((p, q)))  # what a pair attempt signs
                    if eng.history.unchanged(p, q, sig):
                        continue
                    key = (eng.history.count(p, q), tiebreak(eng.params.seed, eng.iteration, p, q))
                    keyed.append((key, p, q, x, y, sig))
    return keyed


def part_order(eng: ComponentHost) -> list[tuple[str, str, str, str, str]]:
    """(p, q, X, Y, signature) of the untried pairs of maps across items, in the
    order :func:`next_part` takes them (an attempt records its own pair only)."""
    return [k[1:] for k in sorted(_untried(eng), key=lambda k: k[0])]


def next_part(eng: ComponentHost) -> tuple[str, str, str, str, str] | None:
    """The next pair of maps :func:`attempt_part` tries (the first of
    :func:`part_order`), or None."""
    keyed = _untried(eng)
    return min(keyed, key=lambda k: k[0])[1:] if keyed else None


def _carried(eng: ComponentHost, p: str, q: str, x: str, y: str, left: str,
             t_pq: Rigid2D) -> Rigid2D:
    """The placement ``t_pq`` of map ``q`` in map ``p`` carried to the items': ``y`` in
    ``x``, or its inverse when ``left`` is ``y``."""
    pose_x, pose_y = eng.tree.map_poses(x)[p], eng.tree.map_poses(y)[q]
    t_xy = pose_x @ t_pq @ pose_y.inverse()
    return t_xy if left == x else t_xy.inverse()


def _settle_on_items(eng: PartHost, p: str, q: str, x: str, y: str, res: MergeResult,
                     note: str, emit: Callable[[Event], None]) -> bool:
    """A pair of maps the rule refused, settled on their items (``items_settle``).

    The pair's placements -- its best and the rivals that made it ambiguous or not
    decisive -- are carried to the items and scored on their renders, where the
    rest of both components is evidence too; beside the items' own candidates (a
    fresh local merge of the renders), the best of them is judged by the whole
    rule at the items' threshold (every guard, probes, second opinion, the pair's
    held placements), and must be decisive there: its best distinct rival leaves
    ``ambiguity_ratio`` times its disagreement, at any score, since the maps alone
    were ambiguous. Only a carried placement that wins there is accepted, as an
    ordinary merge of the items: its re-judging judges the items."""
    if eng.params.ambiguity <= 0:
        return False  # no rivals are measured (the thesis's rule): nothing can be decisive
    left, right = eng._orient(x, y)
    evaluate = eng._evaluator(left, right).evaluate
    carried = []
    for c in res.candidates:
        t = _carried(eng, p, q, x, y, left, c.transform)
        carried.append(Candidate.scored(t, evaluate(t), c.merger or res.merger))
    thr = eng.params.threshold_for(eng.tree.size(left) + eng.tree.size(right))
    rule = eng.params.accept_rule(thr)
    top = max(carried, key=lambda c: c.score)
    if top.score < thr and not rule.decides_below(top.score):
        return False  # cheap: not even a candidate on the items
    verdict, best = eng._judge_items(left, right, carried, rule)
    # The maps alone could not tell their placements apart: the items must, by the
    # margin a best under the threshold needs (point 6), whatever its score.
    ratio = rule.decisive(best.score, verdict.rival)
    why = ""
    if not any(best is c for c in carried):
        why = "the items' own candidate wins"
    elif not verdict.accepted:
        why = verdict.refusal or verdict.note or "not decisive"
    elif ratio is None:
        why = "no distinct rival to measure its margin against"
    elif ratio < rule.ambiguity_ratio:
        why = f"its rival leaves {ratio:.1f}x < {rule.ambiguity_ratio:g}x"
    if why:
        emit(eng._event("fail", left=left, right=right, transform=best.transform,
                         score=best.score, threshold=thr, merger=best.merger,
                         reason=f"{note}: not settled on the items: {why}"))
        return False
    return eng._decide(left, right, best.transform, best.score, thr, best.merger,
                       f"{note}: the maps' placement settled on the items "
                       f"({res.candidates[0].score:.3f} on the maps)", emit, verdict)


def attempt_part(eng: PartHost, p: str, q: str, x: str, y: str, sig: str,
                 emit: Callable[[Event], None]) -> bool:
    """Merge top-level ``x`` and ``y`` if the rule accepts a merge of their maps
    ``p`` (in ``x``) and ``q`` (in ``y``) alone (see the module doc)."""
    note = f"through {p} of {x} and {q} of {y}"
    res, verdict, thr_pq = eng._judge_pair(p, q, sig, emit, note)
    best = res.best
    if best is None or verdict is None:
        return False
    if not verdict.accepted:
        emit(eng._event("fail", left=p, right=q, transform=best.transform, score=best.score,
                         threshold=thr_pq, merger=best.merger,
                         reason=f"{note}: {verdict.refusal or verdict.reason}"))
        if verdict.refusal:
            eng._keep_alternatives(p, q, verdict)
        return eng.params.items_settle and _settle_on_items(eng, p, q, x, y, res, note, emit)
    left, right = eng._orient(x, y)
    t = _carried(eng, p, q, x, y, left, best.transform)
    thr = eng.params.threshold_for(eng.tree.size(left) + eng.tree.size(right))
    rule = eng.params.accept_rule(thr)
    floor = min(thr, rule.decisive_floor) if rule.decides_below(rule.decisive_floor) else thr
    r = eng._evaluator(left, right).evaluate(t)
    if r.score < floor:
        emit(eng._event("fail", left=left, right=right, transform=t, score=r.score,
                         threshold=floor, merger=best.merger,
                         reason=f"{note}: the placement scores {r.score:.3f} < {floor:.3f} "
                                "on the items"))
        return False
    if rule.ambiguity > 0:
        dist, angle = rule.rival_cells * eng._cell(left), math.radians(rule.rival_degrees)
        held = [(o, s) for o, s, _ in eng._doubted(left, right, r.score - rule.ambiguity)]
        walls = shared_walls(r, eng.render(left).resolution, eng.render(right).resolution)
        _, refusal = guard(r.score, best_rival(held, t, dist=dist, angle=angle), None, rule,
                           walls=walls)
        if refusal:
            emit(eng._event("fail", left=left, right=right, transform=t, score=r.score,
                             threshold=floor, merger=best.merger,
                             reason=f"{note}: {refusal} (on the items)"))
            return False
    pq = (p, q) if left == x else (q, p)
    if not eng._decide(left, right, t, r.score, thr if r.score >= thr else floor, best.merger,
                       f"{note}: the maps' merge was accepted ({best.score:.3f}; "
                       f"{verdict.reason})", emit):
        return False
    hid = eng.tree.parent(left)
    if hid is not None:
        eng._through[hid] = pq
    return True
