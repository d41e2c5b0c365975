"""Merging two engine states: the hypothesis trees of two sides of a partition.

When a fleet's network splits, each side keeps a merger and each merger keeps
its own tree, rejected list and merge history. When the network heals, the
merger that stays active takes both states in and continues from one:
:func:`merge_states` (thesis 6, "further research": hypothesis trees per agent
and a hypothesis-tree merging algorithm).

The rules, and how each is kept:

* **No local map is lost, no version goes backwards.** The merged maps are the
  union of both sides', each at the larger of its two versions.
* **Evidence against a transform survives.** Every ``deleted`` rejected entry
  of either side is in the result (a ``deleted`` entry outranks a ``proposal``
  of the same id), and a hypothesis one side holds but the other deleted is not
  in the merged tree.
* **Conflicts are settled by the evidence, not by the side.** Hypotheses with
  the same id are the same merge (ids are content hashes of the components and
  the quantised transform, :func:`~remmerg.global_merging.tree.hypothesis_id`),
  so they coincide. Two hypotheses that claim the same component (the same maps
  placed differently, or grouped differently) are *contested*: the tree is
  rebuilt bottom-up, and among contested ones the better score wins, where the
  score is ``evidence[id]`` (EvaLIM on the newest maps, :func:`evidence`) when
  given, else the score each side last recorded; ties go to the smaller id. A
  loser whose two components are still in the tree becomes a ``proposal``
  rejected entry (doubt, re-scored on newer maps like any failed proposal); one
  that lost a component is dropped with it (thesis 3.2.2, scenario 2).
* **Survivors are re-judged by the normal rule.** A hypothesis keeps the map
  versions it was last evaluated at; wherever the merged versions are newer, the
  engine's next iteration re-evaluates it (EvaLIM against its threshold,
  retuning, the acceptance rule again when its maps grew), exactly as it does
  for any new map version.
* **Merge histories add up.** Attempts are counted per origin (the merger that
  made them, ``state["origin"]``; ``state["history_by"]`` carries the counts
  inherited from earlier merges). Merging takes, per origin and pair, the larger
  count (the two sides share the attempts made before the split), and the
  engine's count of a pair is the sum over origins: attempts made on both sides
  during the partition add up, shared ones count once.
* **Symmetric and idempotent.** Every choice is by content (max, union,
  ordering by score then id), never by argument position, and the output is in
  a canonical order: ``merge_states(a, b) == merge_states(b, a)``, and
  ``canonical(merge_states(a, a)) == canonical(a)``.

Pure: state dicts (:meth:`Engine.to_state`) in, a state dict out;
:func:`evidence` and :func:`contested` help a caller that holds the maps.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

from ..errors import WireFormatError
from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .tree import DELETED, PROPOSAL, pair_key

__all__ = ["merge_states", "contested", "evidence", "canonical", "history_by_origin"]

Pair = tuple[str, str]


def _check(state: Any, name: str) -> dict[str, Any]:
    if not isinstance(state, dict) or not isinstance(state.get("tree"), dict):
        raise WireFormatError(f"state {name}: not an engine state (no tree)")
    return state


def _key(d: Any) -> str:
    """A total order on plain values: their JSON text with sorted keys."""
    return json.dumps(d, sort_keys=True, default=str)


# -- hypotheses ----------------------------------------------------------------
def _hyps(state: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    return {str(h["id"]): h for h in state["tree"]["hypotheses"]}


def _newest(x: dict[str, Any], y: dict[str, Any]) -> dict[str, Any]:
    """Of two records of the same hypothesis, the one evaluated on newer maps
    (the larger sum of versions), then the better score, then by content."""
    def rank(h: dict[str, Any]) -> tuple[int, float, str]:
        return (sum(int(v) for v in dict(h.get("versions", {})).values()),
                float(h["score"]), _key(h))
    return x if rank(x) >= rank(y) else y


def _union_hyps(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    ha, hb = _hyps(a), _hyps(b)
    out = dict(ha)
    for hid, h in hb.items():
        out[hid] = _newest(out[hid], h) if hid in out else h
    return out


def contested(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Ids of the hypotheses of ``a`` or ``b`` that share a component with another
    one of either side: the ones whose fate :func:`merge_states` settles by score."""
    claims: dict[str, set[str]] = {}
    for hid, h in _union_hyps(_check(a, "a"), _check(b, "b")).items():
        for c in (str(h["left"]), str(h["right"])):
            claims.setdefault(c, set()).add(hid)
    return sorted({h for s in claims.values() if len(s) > 1 for h in s})


def _heights(hyps: Mapping[str, dict[str, Any]]) -> dict[str, int]:
    memo: dict[str, int] = {}

    def height(item: str, depth: int = 0) -> int:
        if item not in hyps or depth > len(hyps):
            return 0
        if item not in memo:
            h = hyps[item]
            memo[item] = 1 + max(height(str(h["left"]), depth + 1),
                                 height(str(h["right"]), depth + 1))
        return memo[item]

    return {hid: height(hid) for hid in hyps}


def _same_placement(x: dict[str, Any], y: dict[str, Any], tol: tuple[float, float]) -> bool:
    """Whether ``x`` and ``y`` join the same two items at the same placement."""
    tx, ty = _rigid(x), _rigid(y)
    if (x["left"], x["right"]) == (y["right"], y["left"]):
        ty = ty.inverse()
    elif (x["left"], x["right"]) != (y["left"], y["right"]):
        return False
    return tx.close_to(ty, dist=tol[0], angle=tol[1])


def _rigid(h: Mapping[str, Any]) -> Rigid2D:
    return Rigid2D(float(h["x"]), float(h["y"]), float(h["yaw"]))


def _build_tree(maps: list[str], hyps: dict[str, dict[str, Any]], scores: Mapping[str, float],
                tol: tuple[float, float]) -> tuple[list[dict[str, Any]], list[tuple[dict[str, Any], str]]]:
    """The merged forest, bottom-up: (hypotheses in creation order, losers that
    keep both components, with the reason) -- see the module doc."""
    height = _heights(hyps)
    order = sorted(hyps, key=lambda h: (height[h], -scores[h], h))
    items: set[str] = set(maps)
    parent: dict[str, str] = {}
    kept: list[dict[str, Any]] = []
    lost: list[tuple[dict[str, Any], str]] = []
    for hid in order:
        h = hyps[hid]
        left, right = str(h["left"]), str(h["right"])
        if left not in items or right not in items or left == right:
            continue  # a component lost (or never was): dropped with it
        taken = [parent[c] for c in (left, right) if c in parent]
        if taken:
            winner = hyps[taken[0]]
            if not _same_placement(h, winner, tol):
                lost.append((h, f"lost to {winner['id']} when partitions merged "
                                f"(score {scores[hid]:.3f} <= {scores[winner['id']]:.3f})"))
            continue
        kept.append(h)
        items.add(hid)
        parent[left] = parent[right] = hid
    return kept, lost


# -- rejected entries ----------------------------------------------------------
def _union_rejected(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for e in [*a.get("rejected", []), *b.get("rejected", [])]:
        old = out.get(str(e["id"]))
        if old is None:
            out[str(e["id"])] = e
        elif (old["kind"] == DELETED) == (e["kind"] == DELETED):
            out[str(e["id"])] = old if _key(old) >= _key(e) else e
        elif e["kind"] == DELETED:
            out[str(e["id"])] = e  # evidence against outranks doubt
    return out


def _merge_rejected(union: dict[str, dict[str, Any]], items: set[str], tree_ids: set[str],
                    lost: list[tuple[dict[str, Any], str]], iteration: int) -> list[dict[str, Any]]:
    """Every ``deleted`` entry; proposals whose components exist and that are not
    in the tree; the losers of conflicts as proposals."""
    out = {hid: e for hid, e in union.items()
           if e["kind"] == DELETED or (e["left"] in items and e["right"] in items
                                       and hid not in tree_ids)}
    for h, why in lost:
        if h["id"] not in out:
            out[h["id"]] = {**h, "kind": PROPOSAL, "rejected_at": iteration, "reason": why}
    return [out[k] for k in sorted(out)]


# -- history ---------------------------------------------------------------------
def history_by_origin(state: Mapping[str, Any]) -> dict[str, dict[Pair, int]]:
    """Attempts per origin and pair: ``state["history_by"]`` plus what the engine's
    history counts beyond it, attributed to ``state["origin"]`` (default ``""``)."""
    by: dict[str, dict[Pair, int]] = {}
    for origin, rows in dict(state.get("history_by") or {}).items():
        by[str(origin)] = {pair_key(str(x), str(y)): int(n) for x, y, n in rows}
    own = by.setdefault(str(state.get("origin", "")), {})
    for x, y, n, *_ in state.get("history", []):
        k = pair_key(str(x), str(y))
        extra = int(n) - sum(o.get(k, 0) for o in by.values())
        if extra > 0:
            own[k] = own.get(k, 0) + extra
    return {o: c for o, c in by.items() if c}


def _merge_history(a: Mapping[str, Any], b: Mapping[str, Any],
                   items: set[str]) -> tuple[list[list[Any]], dict[str, list[list[Any]]]]:
    ba, bb = history_by_origin(a), history_by_origin(b)
    by: dict[str, dict[Pair, int]] = {}
    for origin in set(ba) | set(bb):
        ca, cb = ba.get(origin, {}), bb.get(origin, {})
        by[origin] = {k: max(ca.get(k, 0), cb.get(k, 0)) for k in set(ca) | set(cb)
                      if k[0] in items and k[1] in items}
    sig_a = {pair_key(str(r[0]), str(r[1])): str(r[3]) for r in a.get("history", [])}
    sig_b = {pair_key(str(r[0]), str(r[1])): str(r[3]) for r in b.get("history", [])}
    total: dict[Pair, int] = {}
    for counts in by.values():
        for k, n in counts.items():
            total[k] = total.get(k, 0) + n
    # A pair whose last inputs differ between the sides is attempted again.
    rows = [[x, y, n, _agreed_sig(sig_a, sig_b, (x, y))] for (x, y), n in sorted(total.items()) if n > 0]
    out_by = {o: [[x, y, n] for (x, y), n in sorted(c.items()) if n > 0]
              for o, c in sorted(by.items())}
    return rows, {o: r for o, r in out_by.items() if r}


def _agreed_sig(sa: Mapping[Pair, str], sb: Mapping[Pair, str], k: Pair) -> str:
    """The last-attempt signature of pair ``k`` if both sides that attempted it agree."""
    got = {s for s in (sa.get(k), sb.get(k)) if s is not None}
    return got.pop() if len(got) == 1 else ""


# -- the rest of the state ---------------------------------------------------------
def _merge_alternatives(a: Mapping[str, Any], b: Mapping[str, Any],
                        maps: set[str]) -> list[dict[str, Any]]:
    """Pending refused placements by map pair; of two for one pair, the newer."""
    out: dict[Pair, dict[str, Any]] = {}
    for p in [*a.get("alternatives", []), *b.get("alternatives", [])]:
        k = pair_key(str(p["left"]), str(p["right"]))
        if k[0] not in maps or k[1] not in maps:
            continue
        old = out.get(k)
        if old is None or (int(p.get("iteration", 0)), _key(p)) > (int(old.get("iteration", 0)), _key(old)):
            out[k] = p
    return [out[k] for k in sorted(out)]


def _merge_support(a: Mapping[str, Any], b: Mapping[str, Any], tree_ids: set[str]) -> dict[str, str]:
    """Loop-closed pairs of both sides whose hypotheses are both in the tree; a
    hypothesis the two sides pair differently keeps neither (then the acceptance
    rule judges it again like any other)."""
    pairs = {tuple(sorted((str(h), str(p)))) for s in (a, b) for h, p in dict(s.get("support", {})).items()
             if h in tree_ids and p in tree_ids}
    seen: dict[str, int] = {}
    for x, y in pairs:
        seen[x], seen[y] = seen.get(x, 0) + 1, seen.get(y, 0) + 1
    out: dict[str, str] = {}
    for x, y in pairs:
        if seen[x] == seen[y] == 1:
            out[x], out[y] = y, x
    return dict(sorted(out.items()))


def _merge_through(a: Mapping[str, Any], b: Mapping[str, Any], tree_ids: set[str]) -> dict[str, list[str]]:
    """Hypotheses accepted through a pair of their maps (:mod:`.parts`), of both
    sides, that are in the tree; one the two sides record through different pairs
    keeps neither (its re-judging then judges its two items)."""
    seen: dict[str, list[str] | None] = {}
    for s in (a, b):
        for hid, pq in dict(s.get("through", {})).items():
            if hid not in tree_ids:
                continue
            pair = [str(pq[0]), str(pq[1])]
            seen[hid] = pair if seen.get(hid, pair) == pair else None
    return {h: pq for h, pq in sorted(seen.items()) if pq is not None}


def _merge_params(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """Equal parameters as they are; different ones: the smaller by content (the
    fleet should run one configuration; this only keeps the result symmetric)."""
    pa, pb = dict(a.get("params", {})), dict(b.get("params", {}))
    return pa if _key(pa) <= _key(pb) else pb


def _union_sorted(xs: Iterable[Any], keep: int | None = None) -> list[Any]:
    seen = {_key(x): x for x in xs}
    out = [seen[k] for k in sorted(seen, key=lambda k: (int(seen[k].get("iteration", 0)), k))]
    return out if keep is None else out[-keep:] if keep > 0 else []


def merge_states(a: Mapping[str, Any], b: Mapping[str, Any], *,
                 evidence: Mapping[str, float] | None = None,
                 tolerance: tuple[float, float] = (0.15, math.radians(1.5)),
                 origin: str | None = None) -> dict[str, Any]:
    """One engine state from two (see the module doc for the rules).

    Parameters
    ----------
    a, b
        :meth:`Engine.to_state` dicts, optionally with ``origin`` (the merger that
        produced the state) and ``history_by`` (attempts inherited per origin).
    evidence
        Score of hypotheses on the newest maps (:func:`evidence`), by id; it
        settles contested hypotheses. Without it, the recorded scores do.
    tolerance
        (metres, radians) within which two hypotheses over the same two items are
        one placement (the loser is then dropped, not rejected).
    origin
        ``origin`` of the result (default: the smaller of the two, or ``""``).

    Returns
    -------
    dict
        An engine state (``Engine.from_state`` takes it) with ``history_by``.

    Raises
    ------
    WireFormatError
        When ``a`` or ``b`` is not an engine state.
    """
    a, b = _check(dict(a), "a"), _check(dict(b), "b")
    try:
        return _merge(a, b, evidence or {}, tolerance, origin)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise WireFormatError(f"malformed engine state: {exc!r}") from exc


def _merge(a: dict[str, Any], b: dict[str, Any], ev: Mapping[str, float],
           tol: tuple[float, float], origin: str | None) -> dict[str, Any]:
    versions: dict[str, int] = {}
    for s in (a, b):
        for m, v in dict(s["map_versions"]).items():
            versions[str(m)] = max(versions.get(str(m), -1), int(v))
    maps = sorted(versions)
    rejected = _union_rejected(a, b)
    against = {hid for hid, e in rejected.items() if e["kind"] == DELETED}
    hyps = {hid: h for hid, h in _union_hyps(a, b).items() if hid not in against}
    scores = {hid: float(ev.get(hid, h["score"])) for hid, h in hyps.items()}
    kept, lost = _build_tree(maps, hyps, scores, tol)
    tree_ids = {h["id"] for h in kept}
    items = set(maps) | tree_ids
    iteration = max(int(a.get("iteration", 0)), int(b.get("iteration", 0)))
    history, by = _merge_history(a, b, items)
    params = _merge_params(a, b)
    t_loks = [float(s["t_lok"]) for s in (a, b) if s.get("t_lok") is not None]
    judged: dict[str, int] = {}
    for s in (a, b):
        for hid, n in dict(s.get("judged", {})).items():
            if hid in tree_ids:
                judged[hid] = min(judged.get(hid, int(n)), int(n))
    origins = [str(s["origin"]) for s in (a, b) if s.get("origin") is not None]
    log_size = int(params.get("log_size", 1000)) if isinstance(params.get("log_size", 1000), int) else 1000
    return {
        "schema": a.get("schema", b.get("schema")), "params": params, "iteration": iteration,
        "t_lok": max(t_loks) if t_loks else None, "map_versions": {m: versions[m] for m in maps},
        "tree": {"maps": maps, "hypotheses": kept},
        "rejected": _merge_rejected(rejected, items, tree_ids, lost, iteration),
        "history": history, "history_by": by,
        "pending": _union_sorted([*a.get("pending", []), *b.get("pending", [])]),
        "judged": dict(sorted(judged.items())),
        "alternatives": _merge_alternatives(a, b, set(maps)),
        "support": _merge_support(a, b, tree_ids),
        "through": _merge_through(a, b, tree_ids),
        "log": _union_sorted([*a.get("log", []), *b.get("log", [])], log_size),
        "origin": origin if origin is not None else min(origins, default=""),
    }


def canonical(state: Mapping[str, Any]) -> dict[str, Any]:
    """``state`` in the order :func:`merge_states` writes (for comparing states:
    a state and its canonical form are the same state)."""
    s = dict(state)
    hyps = {str(h["id"]): h for h in s["tree"]["hypotheses"]}
    height = _heights(hyps)
    scores = {hid: float(h["score"]) for hid, h in hyps.items()}
    items = set(s["tree"]["maps"]) | set(hyps)
    by = {o: {k: n for k, n in c.items() if k[0] in items and k[1] in items}
          for o, c in history_by_origin(s).items()}
    return {
        **s,
        "map_versions": dict(sorted((str(k), int(v)) for k, v in s["map_versions"].items())),
        "tree": {"maps": sorted(s["tree"]["maps"]),
                 "hypotheses": [hyps[h] for h in sorted(hyps, key=lambda h: (height[h], -scores[h], h))]},
        "rejected": sorted(s.get("rejected", []), key=lambda e: str(e["id"])),
        "history": sorted([list(r) for r in s.get("history", [])], key=lambda r: (r[0], r[1])),
        "history_by": {o: [[x, y, n] for (x, y), n in sorted(c.items())]
                       for o, c in sorted(by.items()) if c},
        "pending": _union_sorted(s.get("pending", [])),
        "judged": dict(sorted(dict(s.get("judged", {})).items())),
        "alternatives": sorted(s.get("alternatives", []),
                               key=lambda p: pair_key(str(p["left"]), str(p["right"]))),
        "support": dict(sorted(dict(s.get("support", {})).items())),
        "through": {str(k): [str(v[0]), str(v[1])]
                    for k, v in sorted(dict(s.get("through", {})).items())},
        "log": _union_sorted(s.get("log", [])),
        "origin": str(s.get("origin", "")),
    }


def evidence(state: Mapping[str, Any], grids: Mapping[str, OccupancyGrid],
             ids: Iterable[str] | None = None) -> dict[str, float]:
    """EvaLIM of ``state``'s hypotheses (``ids``, default all) on ``grids``: each
    between its two components rendered by ``state``'s own tree. A hypothesis
    over a map ``grids`` lacks is left out (its recorded score stands)."""
    from .engine import Engine

    eng = Engine.from_state(dict(state))
    for m, g in grids.items():
        if m in eng.tree.maps:
            eng.update_map(m, g, eng.map_versions()[m])
    opts = eng.params.merge_options()
    want = set(eng.tree.hypotheses) if ids is None else set(ids) & set(eng.tree.hypotheses)
    out: dict[str, float] = {}
    for hid in sorted(want):
        h = eng.tree.get(hid)
        if not all(m in grids for m in eng.tree.leaves(hid)):
            continue
        out[hid] = float(opts.evaluator(eng.render(h.left), eng.render(h.right))
                         .evaluate(h.transform).score)
    return out
