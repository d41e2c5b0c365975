"""Why two roots of a hypothesis tree stay apart: the closest call the rule refused.

The engine logs every placement its rule refuses as a ``fail`` event (score and
reason). For the people reading a tree, the useful part of that log is, for every
two roots that stay apart, the refusal between their maps that came closest: of
the latest iteration that had one (the maps as they ended), the best-scoring.
``remmerg merge`` prints it under its account; the viewer shows it beside the
rejected list. Both read it from the same events: the engine's (:func:`refusal_of`)
or the dicts a merger publishes in its tree (:func:`refusals_from_events`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Refusal", "kept_apart", "refusal_of", "refusals_from_events"]

#: Deepest tree walked for an item's maps (a malformed, cyclic tree stops there).
MAX_DEPTH = 256


@dataclass(frozen=True)
class Refusal:
    """A placement the rule refused between two items, by their maps at the time."""

    iteration: int
    left: frozenset[str]
    right: frozenset[str]
    score: float
    reason: str


def refusal_of(eng: Any, ev: Any) -> Refusal | None:
    """The engine's event ``ev`` as a :class:`Refusal`: a ``fail`` between two
    items with a score (None for any other event)."""
    if ev.kind != "fail" or not ev.right or ev.score is None:
        return None
    try:
        left, right = (frozenset(eng.tree.leaves(i)) for i in (ev.left, ev.right))
    except KeyError:  # an item gone within the iteration
        return None
    return Refusal(ev.iteration, left, right, float(ev.score), ev.reason)


def refusals_from_events(events: Iterable[Any], tree: Mapping[str, Any]) -> list[Refusal]:
    """The refusals among published event dicts (``kind``, ``iteration``, ``items``
    -- a list or its JSON text --, ``score``, ``reason``), their items' maps taken
    from ``tree``'s hypotheses. Events of items the tree no longer holds, and
    anything malformed, are left out: this reads what a network delivered."""
    hyps = {str(h["id"]): h for h in tree.get("hypotheses", []) or []
            if isinstance(h, Mapping) and "id" in h}
    maps = tree.get("maps") or {}

    def leaves(item: str, depth: int = 0) -> frozenset[str] | None:
        h = hyps.get(item)
        if h is None:
            return frozenset({item}) if item in maps else None
        if depth > MAX_DEPTH:
            return None
        sides = [leaves(str(h.get("left")), depth + 1), leaves(str(h.get("right")), depth + 1)]
        return None if None in sides else frozenset().union(*sides)  # type: ignore[arg-type]

    out = []
    for ev in events:
        if not isinstance(ev, Mapping) or ev.get("kind") != "fail":
            continue
        items = ev.get("items")
        try:
            items = json.loads(items) if isinstance(items, str) else items
            score, iteration = float(ev["score"]), int(ev.get("iteration", 0))
        except (TypeError, ValueError, KeyError):
            continue
        if not isinstance(items, list) or len(items) != 2 or score != score:  # NaN
            continue
        sides = [leaves(str(i)) for i in items]
        if sides[0] is None or sides[1] is None:
            continue
        out.append(Refusal(iteration, sides[0], sides[1], score, str(ev.get("reason") or "")))
    return out


def kept_apart(summary: Mapping[str, Any],
               refusals: Iterable[Refusal]) -> list[tuple[str, str, Refusal]]:
    """For every two roots of ``summary`` (``roots``, ``maps``: {map: {"root"}})
    with a refused placement between their maps: the refusal of the latest
    iteration that had one, the best-scoring of that iteration. A refusal whose
    side now lies in two roots (a merge under it deleted since) or inside one root
    is left out. Pairs in ``summary["roots"]`` order."""
    root_of = {str(m): str(p.get("root", m)) for m, p in (summary.get("maps") or {}).items()
               if isinstance(p, Mapping)}
    order = {str(r): i for i, r in enumerate(summary.get("roots") or [])}
    best: dict[tuple[str, str], Refusal] = {}
    for r in refusals:
        sides = [{root_of.get(m, "") for m in side} for side in (r.left, r.right)]
        if any(len(s) != 1 or "" in s for s in sides):
            continue
        a, b = sorted((sides[0].pop(), sides[1].pop()), key=lambda x: (order.get(x, len(order)), x))
        if a == b:
            continue
        old = best.get((a, b))
        if old is None or (r.iteration, r.score) > (old.iteration, old.score):
            best[(a, b)] = r
    return [(a, b, r) for (a, b), r in sorted(
        best.items(), key=lambda kv: (order.get(kv[0][0], len(order)), order.get(kv[0][1], len(order))))]
