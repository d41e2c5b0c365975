"""The acceptance rule: when is a local merge's best candidate believed?

The thesis accepts the best candidate of a local merge when its EvaLIM score
reaches the threshold (0.95). On real buildings that alone lets wrong merges
through, and they are always of two kinds (docs/bench/pair.md, merge.md):

* **ambiguous placements** -- a half-turn in a symmetric hall, or a shift by one
  period of a repeated structure (warehouse aisles, rows of identical offices),
  scoring as well as the truth: EvaLIM cannot tell them apart, so neither can we;
* **thin overlaps** -- two maps that share a few metres of corridor fit
  somewhere, and a small overlap fits well by chance;
* **degenerate overlaps** -- the walls the maps share all run one way (a stretch
  of corridor, the long side of a row of shelves), so nothing holds the placement
  along them and a small feature that repeats (pillars, shelf bays) decides it.

So a candidate at or above the threshold is *refused* (not rejected: the pair is
tried again when its maps change) when a distinct placement scores within
``ambiguity`` of it, or when the maps share less than ``accept_overlap`` of the
smaller map's known cells, or when the shared walls constrain the placement in
one direction only (:func:`remmerg.constraint.constraint_ratio` below
``min_constraint``). Rival placements are the merger's other candidates,
and *probes* of the winner built by :mod:`remmerg.rivals` (half-turn about the
overlap, shifts by the first map's repeat vectors), which a merger returning one
consensus placement never scores.

**Below the threshold, a decisive best is accepted.** The threshold is where a
score alone is believed; it does not carry over to every robot's maps. A noisier
sensor, another mapping pipeline or another resolution scores the true placement
lower (the 8 m lidar robots of ``tools/bench merge --lidar`` put it at 0.87-0.95
where the 3.5 m sensor's maps reach 0.97-0.99), while a wrong placement of the
same maps scores lower still. So a best in [``decisive_floor``, threshold) is
accepted when every guard above passes *and* its best distinct rival (the merger's
other candidates, the second opinions, the probes) leaves at least
``ambiguity_ratio`` times its disagreement unexplained: the evidence is the
margin over the rivals, measured on the maps at hand, not the score's distance
to a constant. A best without a rival to measure its margin against is not
decisive. The hypothesis then keeps ``decisive_floor`` as its threshold
(:attr:`Verdict.threshold`), and the engine re-judges it like any other as its maps grow.

Both the engine (:mod:`remmerg.engine`) and ``remmerg pair`` apply this rule;
``AcceptRule.thesis()`` is the thesis's bare threshold.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .constraint import DEFAULT_MIN_CONSTRAINT, constraint_axes
from .evalim import EvalResult
from .local_merger import DEFAULT_THRESHOLD, MergeOptions, MergeResult, get_merger
from .refinement import refine
from .rivals import probe_rival

__all__ = ["AcceptRule", "MAX_ALTERNATIVES", "Verdict", "best_rival", "distinct_alternatives",
           "guard", "judge", "known_area", "pinned", "probe_rival_placement", "probe_score",
           "shared_walls", "slide_rival"]


#: ``AcceptRule.ambiguity_ratio``: a rival must leave less than 3 times the
#: best's disagreement to make it ambiguous. On the dev pairs (docs/merge.md) the
#: wrong bests that came within the margin of a rival had ratios of 0.8-2.1
#: (those at 2.7 and 3.1 were thin or degenerate), the right ones 1.9-7.6.
DEFAULT_AMBIGUITY_RATIO = 3.0
#: The least disagreement ``1 - score`` a ratio is taken of: at a score of 1.0
#: every rival would otherwise be infinitely worse.
DISAGREEMENT_FLOOR = 0.005
#: ``AcceptRule.min_shared_walls``: the least wall (metres, the mean of both maps'
#: walls that land on the other's known cells) a placement must rest on. A score
#: of 1.000 on a metre of wall is a fit anywhere a room has a metre of wall like it:
#: 7 of the 13 gross-wrong accepts on the dev fleets (all but one later deleted)
#: rested on 0.1-1.6 m, 2 of 585 right ones (both on early staged maps; no fleet's
#: figure changed for them) on 1.1 and 1.4 m (docs/bench/merge.md round 11).
DEFAULT_MIN_SHARED_WALLS = 2.0
#: The same floor for slides along a corridor (:func:`pinned`): a slide that moves
#: one doorway off its place leaves ~1 % of a clean corridor unexplained
#: (tests/test_constraint.py), a slide along a bare corridor nothing. A rival
#: found by sliding must come closer than a rival found elsewhere, because the
#: slide search looks for it on purpose along the one direction the walls leave free.
SLIDE_DISAGREEMENT_FLOOR = 0.002
#: ``AcceptRule.decisive_floor``: the least score a best under the threshold may
#: have and still be accepted as decisive. On the tuning set's 8 m lidar fleets
#: (dev maps, seeds 1-2) the true placements of overlapping pairs scored 0.87-0.99;
#: the issue's real scans from another pipeline 0.86-0.94 at their true transform
#: (and 0.66-0.72 a metre off). Under 0.85 a best is no merge whatever its rivals.
DEFAULT_DECISIVE_FLOOR = 0.85


@dataclass(frozen=True, slots=True)
class AcceptRule:
    """Parameters of the acceptance rule (defaults: the project's; see module doc).

    ``rival_cells`` / ``rival_degrees``: how far a placement must be from the
    best to count as a rival; ``rival_overlap``: the share of the smaller map a
    rival must overlap to count (0: any that scores); ``probe_periods``: repeat
    vectors of the first map probed, each with both signs; ``probe_fits``: other
    fits of the second map on the first (:func:`remmerg.rivals.other_fits`) probed;
    ``rival_mergers``: mergers asked for a second opinion (their candidates are
    rivals) when another merger produced the best -- one returning a single
    consensus placement offers no rival of its own; ``margin_overlap``: below this
    overlap share the ambiguity margin grows as ``ambiguity * margin_overlap /
    overlap`` (less shared map, less evidence: a clearer win is asked; 0: fixed);
    ``min_constraint``: the least ratio of the weaker to the stronger direction in
    which the shared walls pin the placement (:mod:`remmerg.constraint`; 0: no test);
    ``ambiguity_ratio``: a rival within ``ambiguity`` of the best is still not
    ambiguous when it leaves at least this many times the best's disagreement
    (``1 - score``, at least :data:`DISAGREEMENT_FLOOR`) unexplained (0: the
    fixed margin alone, the rule before session 4); ``slide_search``: a
    placement below ``min_constraint`` is refused only when a slide along its
    shared walls (up to ``slide_metres``) rivals it (:func:`pinned`; False: the
    ratio alone refuses, the rule before session 4); ``decisive_floor``: a best
    scoring at least this but under ``threshold`` is accepted when it passes every
    guard and its best distinct rival leaves at least ``ambiguity_ratio`` times its
    disagreement (see the module doc; 0: never, the rule before session 6);
    ``flex_parts``: a best refused as ambiguous is accepted when, judged part by
    part (:mod:`remmerg.local_merging.flex`: tiles of the second map, each with a
    small correction of its own), it scores at least ``threshold`` and every
    distinct rival within the margin leaves at least ``ambiguity_ratio`` times its
    disagreement (off by default: tried in session 11, docs/bench/merge.md round 13).
    """

    threshold: float = DEFAULT_THRESHOLD
    ambiguity: float = 0.05
    accept_overlap: float = 0.2
    probe_rivals: bool = True
    probe_periods: int = 2
    probe_fits: int = 0
    rival_cells: float = 10.0
    rival_degrees: float = 10.0
    rival_overlap: float = 0.2
    rival_mergers: tuple[str, ...] = ("hough",)
    margin_overlap: float = 0.0
    min_constraint: float = DEFAULT_MIN_CONSTRAINT
    ambiguity_ratio: float = DEFAULT_AMBIGUITY_RATIO
    slide_search: bool = True
    slide_metres: float = 6.0
    decisive_floor: float = DEFAULT_DECISIVE_FLOOR
    min_shared_walls: float = DEFAULT_MIN_SHARED_WALLS
    flex_parts: bool = False

    @classmethod
    def thesis(cls, threshold: float = DEFAULT_THRESHOLD) -> AcceptRule:
        """The thesis's rule: the bare threshold, no guard."""
        return cls(threshold=threshold, ambiguity=0.0, accept_overlap=0.0, probe_rivals=False,
                   rival_mergers=(), min_constraint=0.0, ambiguity_ratio=0.0, decisive_floor=0.0,
                   min_shared_walls=0.0)

    @property
    def guarded(self) -> bool:
        return (self.ambiguity > 0 or self.accept_overlap > 0 or self.min_constraint > 0
                or self.min_shared_walls > 0)

    def decides_below(self, score: float) -> bool:
        """Whether a best of ``score`` under the threshold may still be accepted as
        decisive (it then has to pass every guard and out-score its rivals)."""
        return (0.0 < self.decisive_floor <= score < self.threshold and self.ambiguity > 0
                and self.ambiguity_ratio > 0)

    def decisive(self, score: float, rival: float | None) -> float | None:
        """How many times the best's disagreement its best distinct rival leaves
        (None without a rival), for a decision under the threshold."""
        if rival is None:
            return None
        return (1.0 - rival) / max(1.0 - score, DISAGREEMENT_FLOOR)


@dataclass(frozen=True, slots=True)
class Verdict:
    """The rule applied to one best candidate.

    ``accepted``: score >= threshold and no guard refused it, or a decisive best
    under it (``threshold`` is then the rule's ``decisive_floor``: the score the
    hypothesis must keep); ``refusal``: why a candidate at or above the threshold
    is not accepted ("" otherwise: a best under the threshold that is not decisive
    is simply not reached); ``note``: the evidence (best rival's score, overlap
    share) for the log.
    """

    accepted: bool
    score: float | None
    threshold: float
    rival: float | None = None
    overlap_fraction: float | None = None
    refusal: str = ""
    note: str = ""
    #: The placements the guards could not tell apart: the best first, then the
    #: distinct rivals within the ambiguity margin (transform, score), at most
    #: :data:`MAX_ALTERNATIVES`. Filled when the best is refused as ambiguous, so
    #: that the fleet can settle it (:mod:`remmerg.cycles`).
    alternatives: tuple[tuple[Rigid2D, float], ...] = ()

    @property
    def reason(self) -> str:
        """One line for a person: why accepted, refused or not reached."""
        if self.score is None:
            return "no candidate"
        if self.refusal:
            return f"refused: {self.refusal}"
        sep = f"; {self.note}" if self.note else ""
        if self.accepted:
            return f"score {self.score:.3f} >= {self.threshold:.3f}{sep}"
        return f"best candidate {self.score:.3f} < threshold {self.threshold:.3f}{sep}"


#: Alternatives kept per ambiguous refusal (the best and its closest rivals).
MAX_ALTERNATIVES = 4


def distinct_alternatives(scored: Iterable[tuple[Rigid2D, float]], best: Rigid2D, score: float,
                          floor: float, *, dist: float,
                          angle: float) -> tuple[tuple[Rigid2D, float], ...]:
    """``best`` and the placements scoring at least ``floor`` that are distinct from
    it and from each other (farther than ``dist`` / ``angle``), best first, at most
    :data:`MAX_ALTERNATIVES`."""
    out = [(best, score)]
    for t, s in sorted(scored, key=lambda p: -p[1]):
        if s < floor or len(out) >= MAX_ALTERNATIVES:
            break
        if not any(t.close_to(o, dist=dist, angle=angle) for o, _ in out):
            out.append((t, s))
    return tuple(out)


def known_area(grid: OccupancyGrid) -> float:
    """Known area of ``grid`` in square metres."""
    return grid.known_count() * grid.resolution ** 2


def best_rival(scored: Iterable[tuple[Rigid2D, float]], best: Rigid2D, *, dist: float,
               angle: float) -> float | None:
    """Highest score among placements farther than ``dist`` metres or ``angle``
    radians from ``best``; None when there is none."""
    others = [s for t, s in scored if not t.close_to(best, dist=dist, angle=angle)]
    return max(others) if others else None


def probe_rival_placement(evaluate: Callable[[Rigid2D], EvalResult], a: OccupancyGrid,
                          b: OccupancyGrid, t: Rigid2D, score: float, rule: AcceptRule,
                          counts: Callable[[EvalResult], bool],
                          cell: float | None = None) -> tuple[float, Rigid2D] | None:
    """(score, transform) of the best probed rival of ``t``
    (:func:`remmerg.rivals.probe_rival`) that is distinct from ``t`` and ``counts``
    (overlaps enough); None if none."""
    cell = cell or max(a.resolution, b.resolution)
    dist, angle = rule.rival_cells * cell, math.radians(rule.rival_degrees)
    return probe_rival(
        evaluate, a, b, t, periods=rule.probe_periods, fits=rule.probe_fits, min_dist=dist,
        distinct=lambda q, r: not q.close_to(t, dist=dist, angle=angle) and counts(r),
        floor=score - rule.ambiguity - 0.1,
        refine=lambda ev, start: refine(ev, start, cell, steps=((2.0, 1.0), (1.0, 0.5)),
                                        max_moves=4))


def probe_score(evaluate: Callable[[Rigid2D], EvalResult], a: OccupancyGrid, b: OccupancyGrid,
                t: Rigid2D, score: float, rule: AcceptRule,
                counts: Callable[[EvalResult], bool], cell: float | None = None) -> float | None:
    """Score of the best probed rival of ``t`` (:func:`remmerg.rivals.probe_rival`)
    that is distinct from ``t`` and ``counts`` (overlaps enough); None if none."""
    found = probe_rival_placement(evaluate, a, b, t, score, rule, counts, cell)
    return None if found is None else found[0]


def shared_walls(result: EvalResult, a_resolution: float, b_resolution: float) -> float:
    """Metres of wall a placement rests on: the mean over both maps of the length
    of its walls on the other's known cells (EvaLIM counts them on the finer
    lattice, where a coarser map's wall is several cells thick). A wall is taken
    one cell thick: a filled obstacle counts as its cells of wall."""
    fine = min(a_resolution, b_resolution) ** 2
    return 0.5 * (result.compared[0] * fine / a_resolution
                  + result.compared[1] * fine / b_resolution)


def guard(score: float, rival: float | None, overlap_fraction: float | None,
          rule: AcceptRule, *, floor: float = DISAGREEMENT_FLOOR,
          walls: float | None = None) -> tuple[str, str]:
    """(note, refusal) for a candidate at or above the threshold: refusal is why
    a guard refuses it ("" when none does), note the evidence. ``walls``: the
    metres of wall the placement rests on (:func:`shared_walls`; None: not tested)."""
    note = "" if rival is None else f"best distinct rival {rival:.3f}"
    margin = rule.ambiguity
    if rule.margin_overlap > 0 and overlap_fraction:
        margin *= max(1.0, rule.margin_overlap / overlap_fraction)
    if rule.ambiguity > 0 and rival is not None and rival > score - margin:
        ratio = (1.0 - rival) / max(1.0 - score, floor)
        if rule.ambiguity_ratio <= 0 or ratio < rule.ambiguity_ratio:
            return note, f"ambiguous: {note} within {margin:.3f}"
        note += f" (within {margin:.3f}, but it leaves {ratio:.1f}x the disagreement)"
    if rule.accept_overlap > 0 and overlap_fraction is not None:
        note += f"{'; ' if note else ''}overlap {100 * overlap_fraction:.0f}% of the smaller map"
        if overlap_fraction < rule.accept_overlap:
            return note, f"{note} < {100 * rule.accept_overlap:.0f}%"
    if rule.min_shared_walls > 0 and walls is not None:
        note += f"{'; ' if note else ''}walls shared {walls:.1f} m"
        if walls < rule.min_shared_walls:
            return note, f"{note} < {rule.min_shared_walls:g} m"
    return note, ""


def judge(a: OccupancyGrid, b: OccupancyGrid, result: MergeResult, rule: AcceptRule | None = None,
          *, options: MergeOptions | None = None,
          evaluate: Callable[[Rigid2D], EvalResult] | None = None,
          extra: Sequence[tuple[Rigid2D, float, int]] = (), cell: float | None = None,
          rejected: Sequence[Rigid2D] = (), reference_area: float | None = None,
          propose: Callable[[str, OccupancyGrid, OccupancyGrid, Sequence[Rigid2D],
                             MergeOptions | None], MergeResult] | None = None) -> Verdict:
    """Apply the acceptance rule to ``result``'s best candidate (b placed in a).

    Parameters
    ----------
    a, b
        The maps the result was proposed for.
    result
        A local merger's result (candidates best first).
    rule
        The rule; default :class:`AcceptRule` ().
    options
        EvaLIM options for the probes (default: :class:`MergeOptions` ()).
    evaluate
        EvaLIM of one transform of this pair, when the caller has one cached.
    extra
        More rival placements (transform, score, overlap cells), e.g. another
        merger's candidates; they count only where they overlap ``rule.rival_overlap``
        of the smaller map (as probes do; the merger's own candidates always count).
    cell
        Metres per cell for the rival distance (default: the coarser map's).
    rejected
        The pair's rejected transforms, handed to the second-opinion mergers.
    reference_area
        The known area (square metres) that overlap shares are measured against;
        default the smaller map's. The engine passes, for a merge of components,
        the largest local map of the smaller side (:func:`reference_area`), so that
        the share is per contributing map and does not fall as components grow.
    propose
        ``propose(merger name, a, b, rejected, options)``: where the second opinions
        (``rule.rival_mergers``) are computed; default here, by
        :func:`~remmerg.local_merging.local_merger.get_merger` (the engine passes its
        proposer, so that workers may compute them: same inputs, same result).

    Returns
    -------
    Verdict
    """
    rule = rule or AcceptRule()
    best = result.best
    if best is None:
        return Verdict(False, None, rule.threshold)
    below = best.score < rule.threshold
    if not rule.guarded or (below and not rule.decides_below(best.score)):
        return Verdict(not below, best.score, rule.threshold)
    # Shares are of areas, not cell counts: the maps may differ in resolution, and
    # EvaLIM counts its overlap on the finer one.
    cell_area = min(a.resolution, b.resolution) ** 2
    items = max(min(known_area(a), known_area(b)), cell_area)
    smaller = items if reference_area is None else max(min(items, reference_area), cell_area)

    def counts(overlap: int) -> bool:
        # A rival is weighed against the items themselves: one that fits a small
        # part of a large component is less evidence than the best fitting much of it.
        return rule.rival_overlap <= 0 or overlap * cell_area >= rule.rival_overlap * items

    cell = cell or max(a.resolution, b.resolution)
    dist, angle = rule.rival_cells * cell, math.radians(rule.rival_degrees)
    made: list[Callable[[Rigid2D], EvalResult]] = []

    def ev(t: Rigid2D) -> EvalResult:
        # One evaluator for the probes and the slide search, built only if needed.
        if not made:
            made.append(evaluate or (options or MergeOptions()).evaluator(a, b).evaluate)
        return made[0](t)

    pool = [(c.transform, c.score) for c in result.candidates[1:]]
    frac = best.overlap_cells * cell_area / smaller
    walls = shared_walls(ev(best.transform), a.resolution, b.resolution) \
        if rule.min_shared_walls > 0 else None
    if below:
        # Cheap first: a thin overlap, or a rival among the merger's own candidates
        # (rivals only get closer with the second opinions and probes), ends it.
        own = best_rival(pool, best.transform, dist=dist, angle=angle)
        ratio = rule.decisive(best.score, own)
        if frac < rule.accept_overlap:
            return Verdict(False, best.score, rule.threshold, own, frac, "",
                           f"overlap {100 * frac:.0f}% of the smaller map < "
                           f"{100 * rule.accept_overlap:.0f}%")
        if walls is not None and walls < rule.min_shared_walls:
            return Verdict(False, best.score, rule.threshold, own, frac, "",
                           f"walls shared {walls:.1f} m < {rule.min_shared_walls:g} m")
        if ratio is not None and ratio < rule.ambiguity_ratio:
            return Verdict(False, best.score, rule.threshold, own, frac, "",
                           f"not decisive: its candidate at {own:.3f} leaves {ratio:.1f}x "
                           f"< {rule.ambiguity_ratio:g}x")
    won = best.merger or result.merger
    opinions = [(c.transform, c.score, c.overlap_cells) for name in rule.rival_mergers
                if rule.ambiguity > 0 and name != won
                for c in (propose or _propose_here)(name, a, b, rejected, options).candidates]
    pool += [(t, s) for t, s, n in (*extra, *opinions) if counts(n)]
    rival = best_rival(pool, best.transform, dist=dist, angle=angle)
    if rule.ambiguity > 0 and rule.probe_rivals:
        probed = probe_rival_placement(ev, a, b, best.transform, best.score, rule,
                                       lambda r: counts(r.overlap_cells), cell)
        if probed is not None:
            pool.append((probed[1], probed[0]))
            if rival is None or probed[0] > rival:
                rival = probed[0]
    note, refusal = guard(best.score, rival, frac, rule, walls=walls)
    if below:
        ratio = rule.decisive(best.score, rival)
        if not refusal:
            if ratio is None:
                refusal = "no distinct rival to measure its margin against"
            elif ratio < rule.ambiguity_ratio:
                refusal = f"not decisive: it leaves {ratio:.1f}x < {rule.ambiguity_ratio:g}x"
            else:
                note, refusal = pinned(a, b, best.transform, rule, note, evaluate=ev,
                                       score=best.score, cell=cell)
        if refusal:
            return Verdict(False, best.score, rule.threshold, rival, frac, "", refusal)
        return Verdict(True, best.score, rule.decisive_floor, rival, frac, "",
                       f"decisive under the threshold {rule.threshold:.3f}: {note}; the rival "
                       f"leaves {ratio:.1f}x the best's disagreement")
    alternatives: tuple[tuple[Rigid2D, float], ...] = ()
    if refusal.startswith("ambiguous"):
        alternatives = distinct_alternatives(pool, best.transform, best.score,
                                             best.score - 2 * rule.ambiguity, dist=dist,
                                             angle=angle)
        if rule.flex_parts and len(alternatives) > 1:
            settled = settle_part_by_part(a, b, alternatives, rule, options)
            if settled:
                note, refusal, alternatives = f"{note}; {settled}", "", ()
    if not refusal:
        note, refusal = pinned(a, b, best.transform, rule, note, evaluate=ev, score=best.score,
                               cell=cell)
    return Verdict(not refusal, best.score, rule.threshold, rival, frac, refusal, note,
                   alternatives)


def settle_part_by_part(a: OccupancyGrid, b: OccupancyGrid,
                        alternatives: Sequence[tuple[Rigid2D, float]], rule: AcceptRule,
                        options: MergeOptions | None = None) -> str:
    """Whether the part-by-part score (:func:`remmerg.local_merging.flex.flex_score`)
    settles an ambiguous best: ``alternatives`` are the best then its distinct
    rivals within the margin. The best must score at least ``rule.threshold`` part
    by part, and every rival leave at least ``rule.ambiguity_ratio`` times its
    disagreement. Returns the note for the log ("" when it does not settle)."""
    from .flex import flex_score, tiles

    ev = (options or MergeOptions()).evaluator(a, b)
    parts = tiles(b)
    best = flex_score(ev, alternatives[0][0], parts)
    if best.score < rule.threshold:
        return ""
    worst = None
    for t, _ in alternatives[1:]:
        rival = flex_score(ev, t, parts)
        ratio = (1.0 - rival.score) / max(1.0 - best.score, DISAGREEMENT_FLOOR)
        if ratio < rule.ambiguity_ratio:
            return ""
        if worst is None or rival.score > worst[0]:
            worst = (rival.score, ratio)
    assert worst is not None
    return (f"settled part by part: {best.score:.3f} against the rivals' best "
            f"{worst[0]:.3f} ({worst[1]:.1f}x)")


def _propose_here(name: str, a: OccupancyGrid, b: OccupancyGrid, rejected: Sequence[Rigid2D],
                  options: MergeOptions | None) -> MergeResult:
    return get_merger(name).propose(a, b, rejected, options)


def pinned(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D, rule: AcceptRule,
           note: str = "", *, evaluate: Callable[[Rigid2D], EvalResult] | None = None,
           score: float | None = None, cell: float | None = None) -> tuple[str, str]:
    """(note, refusal) of the degeneracy test (:mod:`remmerg.constraint`) for b
    placed in a by ``t``: ``note`` extended with the constraint ratio, refusal
    "" unless the ratio is below ``rule.min_constraint`` (0: no test).

    Shared walls that all run one way are not refused for that alone when
    ``evaluate`` and ``score`` are given and ``rule.slide_search`` is on: ``t`` is
    slid along the walls (:func:`slide_rival`), and only a slid placement that
    rivals ``t`` (within ``rule.ambiguity``, by the ratio rule too) refuses it. A
    doorway, a wall's end or a corner that the ratio weighs little still pins the
    placement; a corridor that is the same all along, or repeats (shelf bays,
    pillars), does not.
    """
    if rule.min_constraint <= 0:
        return note, ""
    ratio, _, weak = constraint_axes(a, b, t)
    note += f"{'; ' if note else ''}constraint {ratio:.2f}"
    if ratio >= rule.min_constraint:
        return note, ""
    refusal = (f"degenerate overlap: the shared walls pin the placement in one "
               f"direction only (constraint {ratio:.2f} < {rule.min_constraint:.2f})")
    if evaluate is None or score is None or not rule.slide_search:
        return note, refusal
    cell = cell or max(a.resolution, b.resolution)
    slid = slide_rival(evaluate, t, weak, cell, rule)
    if slid is None:
        return note + "; no slide along the walls scores", ""
    s_slid, offset = slid
    _, ambiguous = guard(score, s_slid, None, replace(rule, margin_overlap=0.0),
                         floor=SLIDE_DISAGREEMENT_FLOOR)
    if ambiguous:
        return note, (f"{refusal}, and a slide of {offset:+.1f} m along them scores "
                      f"{s_slid:.3f}")
    return note + f"; pinned along the walls (best slide {s_slid:.3f} at {offset:+.1f} m)", ""


#: A slid placement is weighed only while it keeps this share of the placement's
#: overlap: sliding a map off the other's known area leaves its distinctive part
#: (a room seen through a door, a corridor's end) over unknown cells, which EvaLIM
#: does not count for or against -- that tests how far the maps reach, not how
#: firmly the walls pin the placement.
SLIDE_KEEP_OVERLAP = 0.75


def slide_rival(evaluate: Callable[[Rigid2D], EvalResult], t: Rigid2D, axis: np.ndarray,
                cell: float, rule: AcceptRule) -> tuple[float, float] | None:
    """Best score of ``t`` slid along ``axis`` (a unit vector in the first map's
    frame) by at least ``rule.rival_cells`` cells and at most ``rule.slide_metres``:
    (score, offset in metres), or None when no slid placement keeps
    :data:`SLIDE_KEEP_OVERLAP` of ``t``'s overlap. The slide stays on the axis (the best few offsets are searched cell by
    cell around): a free hill-climb would also step across the walls, where
    unknown space beyond them forgives any misfit."""
    lo, hi = rule.rival_cells * cell, max(rule.slide_metres, 2 * rule.rival_cells * cell)
    step = max(2.0 * cell, (hi - lo) / 24)
    offsets = np.arange(lo, hi + 1e-9, step)

    keep = SLIDE_KEEP_OVERLAP * evaluate(t).overlap_cells

    def at(d: float) -> float:
        r = evaluate(Rigid2D(float(d * axis[0]), float(d * axis[1]), 0.0) @ t)
        return r.score if r.overlap_cells >= keep else 0.0

    tried = sorted(((at(d), float(d)) for d in (*offsets, *(-offsets))), reverse=True)
    if not tried or tried[0][0] <= 0:
        return None
    best = tried[0]
    for _, d in tried[:3]:
        for k in range(-3, 4):
            e = d + k * cell
            if abs(e) >= lo and (sc := at(e)) > best[0]:
                best = (sc, e)
    return best
