"""Ceilings of a fleet: how many of its robots any merger could join, from its truth.

Three bounds on the largest hypothesis, each tighter than the one before, all
measured on a fleet's final maps and its ground truth (``fleet.maps``,
``fleet.truth``):

* :func:`ceilings` (*connectivity*): the largest group joined through pairs whose
  true placement overlaps at least 20 % / 10 % of the smaller map. No rule on
  pairs of maps can join more.
* :func:`decidable_ceiling`: the largest group through pairs (sharing >= 20 %)
  whose truth the engine's rule accepts had the search found it.
* :func:`fleet_decidable_ceiling`: the largest group an engine that only ever
  made right merges could build with the rule, judging whole groups of maps
  rendered at their true poses as well as pairs of their maps. What it leaves out
  the rule cannot take even with the whole fleet's evidence in hand: placements
  that EvaLIM scores as well as (or better than) the truth, e.g. the bays of a
  building that repeats itself.

The truth is hill-climbed on EvaLIM before it is judged, as the mergers polish
their bests, and put first among the merger's own candidates (its rivals).
"""

from __future__ import annotations

from typing import Any

from remmerg.tools.judging import largest_connected

from remmerg.global_merging.engine_params import EngineParams
from remmerg.local_merging.acceptance import Verdict, judge, known_area
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.render import render_global
from remmerg.maps.transform import Rigid2D

__all__ = ["ceilings", "decidable_ceiling", "fleet_decidable_ceiling", "true_overlaps",
           "truth_verdict"]

#: Groups are joined only where a pair of their maps shares at least this much of
#: the smaller map at the truth (below, nothing anchors a placement).
FLEET_MIN_SHARE = 0.1
#: At most this many joins are tried for one fleet (a bound on the loop: a fleet of
#: n robots needs at most n - 1 joins, each after at most n^2 / 2 tries).
MAX_TRIES = 2000


def true_overlaps(fleet: Any, params: EngineParams) -> list[tuple[str, str, Any, Rigid2D, float]]:
    """(a, b, evaluator, true transform of b in a, overlap share) of every pair of
    the fleet's final maps: the shared cells at the truth over the smaller map's known cells."""
    names = sorted(fleet.maps)
    opts = params.merge_options()
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ga, gb = fleet.maps[a], fleet.maps[b]
            ev = opts.evaluator(ga, gb)
            truth = fleet.truth[a].inverse() @ fleet.truth[b]
            share = ev.evaluate(truth).overlap_cells / max(1, min(ga.known_count(), gb.known_count()))
            out.append((a, b, ev, truth, share))
    return out


def ceilings(fleet: Any, params: EngineParams) -> tuple[int, int]:
    """Largest groups reachable through pairs whose true placement overlaps at least
    20 % and at least 10 % of the smaller map's known cells (the connectivity ceiling)."""
    names = sorted(fleet.maps)
    shares = {(a, b): share for a, b, _, _, share in true_overlaps(fleet, params)}
    return tuple(largest_connected(names, [p for p, f in shares.items() if f >= lim])
                 for lim in (0.2, 0.1))  # type: ignore[return-value]


def truth_verdict(a: OccupancyGrid, b: OccupancyGrid, truth: Rigid2D, params: EngineParams,
                  evaluate: Any = None, reference_area: float | None = None) -> tuple[Verdict, float]:
    """The rule's verdict on the truth of ``b`` in ``a``, hill-climbed on EvaLIM and
    put first among the merger's own candidates, with second opinion and probes;
    and the climbed truth's score."""
    from remmerg.local_merging.local_merger import Candidate, MergeResult, get_merger
    from remmerg.local_merging.refinement import refine

    opts, rule = params.merge_options(), params.accept_rule(params.threshold)
    evaluate = evaluate or opts.evaluator(a, b).evaluate
    t, r = refine(evaluate, truth, max(a.resolution, b.resolution))
    found = get_merger(params.merger).propose(a, b, (), opts)
    res = MergeResult((Candidate.scored(t, r, "oracle"), *found.candidates), merger="oracle")
    verdict = judge(a, b, res, rule, options=opts, evaluate=evaluate,
                    reference_area=reference_area)
    return verdict, r.score


def decidable_ceiling(fleet: Any, params: EngineParams) -> tuple[int, dict[str, int]]:
    """The largest group reachable through pairs the rule would accept if the
    search had found the truth: for every pair of final maps whose true placement
    overlaps >= 20 % of the smaller map, the truth (hill-climbed on EvaLIM, as the
    mergers polish their bests) is put first among the merger's own candidates and
    judged by the engine's rule at the threshold, second opinion and probes included.
    What separates the connectivity ceiling from this one is evidence no EvaLIM
    rule on the pair can use: the truth not scoring clearly above a distinct
    placement (ambiguous; a repeated or symmetric world), too little shared (thin),
    shared walls all one way (degenerate), or a truth under the decisive floor.
    Returns (largest group, {reason: pairs}) over the pairs sharing >= 20 %."""
    names = sorted(fleet.maps)
    rule = params.accept_rule(params.threshold)
    links, why = [], {}
    for a, b, ev, truth, share in true_overlaps(fleet, params):
        if share < 0.2:
            continue
        verdict, score = truth_verdict(fleet.maps[a], fleet.maps[b], truth, params, ev.evaluate)
        if verdict.accepted:
            links.append((a, b))
            continue
        reason = undecidable(verdict, score, rule)
        why[reason] = why.get(reason, 0) + 1
    return largest_connected(names, links), why


def fleet_decidable_ceiling(fleet: Any, params: EngineParams) -> tuple[int, dict[str, int]]:
    """The largest group an engine that only ever made right merges could reach
    with the rule. Every group is rendered at its maps' true poses (no drift of a
    wrong or imprecise merge under it). Starting from lone maps, two groups are
    joined when a pair of their maps, each alone, is decidable (the engine's
    merge through a pair of maps) or the rule accepts the truth of one group's
    render in the other's, reference area per contributing map as in the engine;
    greedily, until no two groups join. Only groups with a pair of maps sharing
    >= :data:`FLEET_MIN_SHARE` are tried. Returns (largest group, {reason: refused
    joins}), the reasons of the joins still refused at the end."""
    names = sorted(fleet.maps)
    rule = params.accept_rule(params.threshold)
    share: dict[tuple[str, str], float] = {}
    for a, b, _, _, s in true_overlaps(fleet, params):
        share[(a, b)] = share[(b, a)] = s
    pair_why: dict[tuple[str, str], str] = {}

    def lone(m: str, n: str) -> str:
        """"" if the rule takes the truth of the pair of maps alone, else why not."""
        if (m, n) not in pair_why:
            truth = fleet.truth[m].inverse() @ fleet.truth[n]
            verdict, score = truth_verdict(fleet.maps[m], fleet.maps[n], truth, params)
            pair_why[(m, n)] = "" if verdict.accepted else undecidable(verdict, score, rule)
        return pair_why[(m, n)]

    def render(group: list[str]) -> OccupancyGrid:
        if len(group) == 1:
            return fleet.maps[group[0]]
        return render_global({m: fleet.maps[m] for m in group},
                             {m: fleet.truth[group[0]].inverse() @ fleet.truth[m] for m in group})

    def joinable(g1: list[str], g2: list[str]) -> str:
        """"" if the two groups join, else why not."""
        cross = [(m, n) for m in g1 for n in g2 if share[(m, n)] >= FLEET_MIN_SHARE]
        first = ""
        for m, n in cross:
            why = lone(m, n)
            if not why:
                return ""
            first = first or why
        if len(g1) == 1 and len(g2) == 1:
            return first
        ref = min(max(known_area(fleet.maps[m]) for m in g) for g in (g1, g2))
        verdict, score = truth_verdict(render(g1), render(g2),
                                       fleet.truth[g1[0]].inverse() @ fleet.truth[g2[0]],
                                       params, reference_area=ref)
        return "" if verdict.accepted else undecidable(verdict, score, rule)

    groups = [[n] for n in names]
    refused: dict[tuple[tuple[str, ...], tuple[str, ...]], str] = {}
    tries = 0
    changed = True
    while changed and tries < MAX_TRIES:
        changed = False
        for x in range(len(groups)):
            for y in range(x + 1, len(groups)):
                key = (tuple(groups[x]), tuple(groups[y]))
                if key in refused or max(share[(m, n)] for m in key[0] for n in key[1]) < FLEET_MIN_SHARE:
                    continue
                tries += 1
                why = joinable(groups[x], groups[y])
                if why:
                    refused[key] = why
                    continue
                groups[x] = groups[x] + groups.pop(y)
                changed = True
                break
            if changed:
                break
    out: dict[str, int] = {}
    for (g1, g2), why in refused.items():
        if list(g1) in groups and list(g2) in groups:
            out[why] = out.get(why, 0) + 1
    return max(len(g) for g in groups) if groups else 0, out


def undecidable(verdict: Any, score: float, rule: Any) -> str:
    """Why the rule refuses a truth: ambiguous, thin, degenerate, not decisive (under
    the threshold, its rival too close by the ratio, or none) or under the floor."""
    why = verdict.refusal or verdict.note
    if score < rule.threshold and not rule.decides_below(score):
        return "under the floor"
    for word, name in (("ambiguous", "ambiguous"), ("degenerate", "degenerate"),
                       ("of the smaller map <", "thin"), ("decisive", "not decisive"),
                       ("no distinct rival", "not decisive")):
        if word in why:
            return name
    return why.split(":")[0] or "refused"
