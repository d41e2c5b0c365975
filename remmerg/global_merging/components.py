"""Component merging (thesis 5.3.3's proposal), split from :mod:`remmerg.engine`.

When every pair of top-level items has been attempted on its current data (a
deadlock in the thesis's terms) and attempts remain, the engine tries a
top-level item ``x`` against each *part* ``sub`` of another top-level item ``y``:
a local merge with the part, placed in ``y`` by the part's pose, then evaluated
against the whole of ``y``. Off by default (``component_merging``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from ..local_merging.acceptance import Verdict, best_rival, guard, pinned, shared_walls
from ..local_merging.evalim import EvalResult
from ..maps.transform import Rigid2D
from .events import Event

if TYPE_CHECKING:
    from .component_host import ComponentHost as Engine

__all__ = ["attempt_component", "next_component", "tiebreak"]


def tiebreak(*parts: object) -> int:
    """A deterministic pseudo-random integer of ``parts`` (seeded tie-breaks)."""
    return int(hashlib.sha1("|".join(map(str, parts)).encode()).hexdigest()[:12], 16)


def next_component(eng: Engine) -> tuple[str, str, str, str] | None:
    """(x, y, sub, signature) of the least attempted untried placement of a
    top-level item ``x`` against a part ``sub`` of another top-level item ``y``."""
    top = eng._top()
    best: tuple[tuple[int, int], str, str, str, str] | None = None
    for x in top:
        for y in top:
            if x == y or eng.tree.is_map(y):
                continue
            for sub in eng.tree.descendants(y):
                sig = eng._signature(x, sub, y)
                if eng.history.unchanged(x, sub, sig):
                    continue
                key = (eng.history.count(x, sub),
                       tiebreak(eng.params.seed, eng.iteration, x, sub, y))
                if best is None or key < best[0]:
                    best = (key, x, y, sub, sig)
    return None if best is None else best[1:]


def attempt_component(eng: Engine, x: str, y: str, sub: str, sig: str,
                       emit: Callable[[Event], None]) -> bool:
    """Merge top-level ``x`` into ``y`` through ``sub``, a part of ``y``."""
    rejected = eng._usable_rejections(sub, x, emit)
    res = eng._propose(sub, x, rejected)
    eng.history.record(x, sub, sig)
    thr = eng.params.threshold_for(eng.tree.size(y) + eng.tree.size(x))
    note = f"component merging: {x} against {sub} of {y}"
    emit(eng._event("propose", left=y, right=x, threshold=thr, merger=res.merger,
                     reason=f"{note}: {len(res.candidates)} candidates"))
    whole_rejected = eng._usable_rejections(y, x, emit)
    pose = eng.tree.poses(y)[sub]
    placed: list[tuple[Rigid2D, float, int, bool, EvalResult]] = []  # ..., passes, EvaLIM
    evaluator = eng._evaluator(y, x) if res.candidates else None
    tol = eng._tolerance(y)
    local_thr = eng.params.threshold_for(eng.tree.size(sub) + eng.tree.size(x))
    for c in res.candidates:
        t = pose @ c.transform
        if any(t.close_to(o, dist=tol[0], angle=tol[1]) for o in whole_rejected):
            continue
        assert evaluator is not None
        r = evaluator.evaluate(t)
        # Only a successful local merge with the part is worth placing in the
        # whole; the others still count as rivals of the chosen placement.
        placed.append((t, r.score, r.overlap_cells, c.score >= local_thr, r))
    eligible = [p for p in placed if p[3]]
    if not eligible:
        emit(eng._event("fail", left=y, right=x, threshold=thr, merger=res.merger,
                         reason=f"{note}: {res.reason or 'no new placement passes'}"))
        return False
    best = max(eligible, key=lambda p: p[1])
    rule = eng.params.accept_rule(thr)
    dist, angle = eng.params.rival_cells * eng._cell(y), math.radians(rule.rival_degrees)
    rival = best_rival([(p[0], p[1]) for p in placed], best[0], dist=dist, angle=angle)
    smaller = max(1, min(eng.render(y).known_count(), eng.render(x).known_count()))
    walls = shared_walls(best[4], eng.render(y).resolution, eng.render(x).resolution)
    more, refusal = (guard(best[1], rival, best[2] / smaller, rule, walls=walls)
                     if rule.guarded else ("", ""))
    if not refusal and best[1] >= thr:
        more, refusal = pinned(eng.render(y), eng.render(x), best[0], rule, more)
    verdict = Verdict(not refusal and best[1] >= thr, best[1], thr, rival, best[2] / smaller,
                      refusal, more)
    return eng._decide(y, x, best[0], best[1], thr,
                        f"{res.merger or eng.merger.name}+component", note, emit, verdict)
