"""The acceptance rule (remmerg.local_merging.acceptance), applied to one local merge result: the
bare threshold of the thesis, and the guards that refuse ambiguous placements and
thin overlaps without calling them wrong."""

from __future__ import annotations

import numpy as np
import pytest

from remmerg.local_merging.acceptance import (
    AcceptRule,
    Verdict,
    best_rival,
    guard,
    judge,
    shared_walls,
)
from remmerg.local_merging.local_merger import Candidate, MergeOptions, MergeResult
from remmerg.local_merging.rivals import half_turn
from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid
from remmerg.maps.transform import Rigid2D
from tests.test_rivals import PERIOD, RES, aisles, asymmetric_room, symmetric_room, window


def one(a, b, t: Rigid2D) -> MergeResult:
    """A result holding one candidate, scored by EvaLIM (a one-placement merger)."""
    return MergeResult((Candidate.scored(t, MergeOptions().evaluator(a, b).evaluate(t), "x"),))


def test_no_candidate_is_not_accepted():
    a = window(aisles(), 0, 240)
    v = judge(a, a, MergeResult((), "nothing"))
    assert not v.accepted and v.score is None and v.reason == "no candidate"


def test_below_threshold_is_not_accepted_and_not_refused():
    w = asymmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    res = one(a, b, Rigid2D(3.0 + 8 * RES, 0.0, 0.1))
    assert res.best is not None and res.best.score < 0.95
    v = judge(a, b, res)
    assert not v.accepted and v.refusal == "" and "< threshold" in v.reason


def test_a_unique_placement_is_accepted_with_its_evidence():
    w = asymmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    v = judge(a, b, one(a, b, Rigid2D(3.0, 0.0, 0.0)), AcceptRule(rival_mergers=()))
    assert v.accepted and v.refusal == ""
    assert v.overlap_fraction is not None and v.overlap_fraction > 0.9
    assert "overlap" in v.reason


def test_a_half_turn_of_a_symmetric_room_is_refused_as_ambiguous():
    w = symmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    flipped = half_turn(Rigid2D(3.0, 0.0, 0.0), np.array([4.0, 2.5]))
    res = one(a, b, flipped)
    assert res.best is not None and res.best.score >= 0.95
    v = judge(a, b, res)
    assert not v.accepted and v.refusal.startswith("ambiguous")
    assert v.rival is not None and v.rival > res.best.score - 0.05
    assert judge(a, b, res, AcceptRule.thesis()).accepted  # the bare threshold takes it


def test_a_shift_by_one_aisle_is_refused_by_the_period_probe():
    w = aisles()
    a, b = window(w, 0, 240), window(w, 60, 140, frame_x=6.0)
    wrong = Rigid2D(PERIOD * RES, 0.0, 0.0) @ Rigid2D(6.0, 0.0, 0.0)
    res = one(a, b, wrong)
    assert not judge(a, b, res).accepted
    assert judge(a, b, res, AcceptRule(probe_rivals=False, rival_mergers=())).accepted
    # A Hough second opinion holds the other aisles too.
    assert not judge(a, b, res, AcceptRule(probe_rivals=False)).accepted


def test_a_thin_overlap_is_refused():
    w = asymmetric_room()
    # B is the right-hand quarter of the room seen from a frame shifted 3 m; A the
    # left two thirds: they share 10 columns of 20.
    a, b = window(w, 0, 55), window(w, 45, 80, frame_x=3.0)
    res = one(a, b, Rigid2D(3.0, 0.0, 0.0))
    assert res.best is not None and res.best.score >= 0.95
    v = judge(a, b, res, AcceptRule(accept_overlap=0.5))
    assert not v.accepted and "overlap" in v.refusal
    assert judge(a, b, res, AcceptRule(accept_overlap=0.1)).accepted


def test_another_mergers_rival_counts_only_where_it_overlaps():
    w = asymmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    res = one(a, b, Rigid2D(3.0, 0.0, 0.0))
    far = Rigid2D(30.0, 0.0, 0.0)
    rule = AcceptRule(probe_rivals=False, rival_mergers=())
    assert not judge(a, b, res, rule, extra=[(far, 0.99, 10 ** 6)]).accepted
    assert judge(a, b, res, rule, extra=[(far, 0.99, 3)]).accepted


def test_best_rival_ignores_placements_near_the_best():
    best = Rigid2D(1.0, 1.0, 0.0)
    near, far = Rigid2D(1.05, 1.0, 0.01), Rigid2D(3.0, 1.0, 0.0)
    assert best_rival([(near, 0.99)], best, dist=0.5, angle=0.2) is None
    assert best_rival([(near, 0.99), (far, 0.7)], best, dist=0.5, angle=0.2) == 0.7


@pytest.mark.parametrize("rival, frac, refused", [
    (None, 0.5, False), (0.90, 0.5, False), (0.96, 0.5, True), (None, 0.1, True)])
def test_guard_refuses_close_rivals_and_thin_overlaps(rival, frac, refused):
    note, refusal = guard(0.98, rival, frac, AcceptRule())
    assert bool(refusal) == refused
    assert ("rival" in note) == (rival is not None)


def test_verdict_reason_reads_well():
    assert Verdict(True, 0.97, 0.95).reason == "score 0.970 >= 0.950"
    assert Verdict(False, 0.97, 0.95, refusal="ambiguous: x").reason == "refused: ambiguous: x"


def test_candidates_on_rejected_transforms_are_skipped_but_reported():
    from remmerg.local_merging.local_merger import LocalMerger

    w = asymmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    t1, t2 = Rigid2D(3.0, 0.0, 0.0), Rigid2D(3.0, 0.0, np.pi)

    class Two(LocalMerger):
        name = "two"

        def _propose(self, a, b, options):
            ev = options.evaluator(a, b).evaluate
            return [Candidate.scored(t, ev(t), self.name) for t in (t1, t2)]

    res = Two().propose(a, b, [t2])
    assert [c.transform for c in res.candidates] == [t1]
    assert [c.transform for c in res.skipped] == [t2]
    everything = Two().propose(a, b, [t1, t2])
    assert not everything and len(everything.skipped) == 2


def test_the_engine_counts_skipped_placements_as_rivals_unless_deleted():
    from remmerg.global_merging.engine import Engine, EngineParams
    from remmerg.global_merging.tree import DELETED, PROPOSAL, Hypothesis

    w = asymmetric_room()
    eng = Engine(EngineParams(merger="hough"))
    eng.update_map("A", window(w, 0, 80), 0)
    eng.update_map("B", window(w, 0, 80, frame_x=3.0), 0)
    eng.iterate()  # takes the maps in
    assert not list(eng.rejected.for_pair("A", "B"))
    t_p, t_d = Rigid2D(9.0, 0.0, 0.0), Rigid2D(-9.0, 0.0, 0.0)
    for t, kind in ((t_p, PROPOSAL), (t_d, DELETED)):
        eng.rejected.add(Hypothesis.make("A", "B", t, 0.5, 0.95, cell=RES), kind=kind)
    skipped = [Candidate(t, 0.97, overlap_cells=500) for t in (t_p, t_d)]
    rivals = eng._doubted("A", "B", 0.9, skipped)
    assert [(t, s) for t, s, _ in rivals] == [(t_p, 0.97)]  # stale proposal score 0.5 not counted


def test_an_overlap_scaled_margin_asks_thin_overlaps_for_a_clearer_win():
    # Best 0.98, rival 0.92: a clear win at the fixed 0.05 margin; at 25 % overlap
    # with margin_overlap 0.5 the margin doubles to 0.10 and the win is not clear.
    assert guard(0.98, 0.92, 0.25, AcceptRule())[1] == ""
    note, refusal = guard(0.98, 0.92, 0.25, AcceptRule(margin_overlap=0.5, ambiguity_ratio=0))
    assert refusal.startswith("ambiguous") and "0.100" in refusal
    assert guard(0.98, 0.92, 0.6, AcceptRule(margin_overlap=0.5))[1] == ""  # ample overlap


# -- session 4: evidence-based margins and shares (issue 13) ---------------------------
@pytest.mark.parametrize("best, rival, ratio, ambiguous", [
    (0.98, 0.94, 3.0, False),   # within 0.05, but the rival leaves 3x the disagreement
    (0.98, 0.94, 0.0, True),    # the fixed margin alone (before session 4)
    (0.97, 0.94, 3.0, True),    # 2x: the rival explains the maps nearly as well
    (1.00, 0.99, 3.0, True),    # a perfect best: the disagreement floor (0.005) applies
    (1.00, 0.98, 3.0, False),
])
def test_a_rival_is_ambiguous_only_if_it_explains_the_maps_nearly_as_well(
        best, rival, ratio, ambiguous):
    _, refusal = guard(best, rival, 0.5, AcceptRule(ambiguity_ratio=ratio))
    assert refusal.startswith("ambiguous") == ambiguous


def test_overlap_shares_are_of_areas_whatever_the_resolutions():
    from remmerg.maps.grid import OccupancyGrid

    w = asymmetric_room()
    a, fine = window(w, 0, 55), window(w, 45, 80, frame_x=3.0)
    # the same view of the room at twice the cell size
    coarse_states = np.ascontiguousarray(fine.states()[::2, ::2])
    coarse = OccupancyGrid.from_states(coarse_states, 2 * RES, fine.origin)
    rule = AcceptRule(probe_rivals=False, rival_mergers=(), min_constraint=0.0)
    t = Rigid2D(3.0, 0.0, 0.0)
    v_fine, v_coarse = judge(a, fine, one(a, fine, t), rule), judge(a, coarse, one(a, coarse, t), rule)
    assert v_fine.overlap_fraction == pytest.approx(v_coarse.overlap_fraction, rel=0.15)
    assert v_coarse.overlap_fraction <= 1.05


def test_a_merge_of_components_is_measured_per_contributing_map():
    w = asymmetric_room()
    a, b = window(w, 0, 55), window(w, 45, 80, frame_x=3.0)
    res = one(a, b, Rigid2D(3.0, 0.0, 0.0))
    rule = AcceptRule(accept_overlap=0.5, probe_rivals=False, rival_mergers=(), min_constraint=0)
    assert not judge(a, b, res, rule).accepted  # a third of B: thin
    # As parts of components whose largest local map is the size of that overlap,
    # the same shared cells are the whole of a map: not thin.
    shared = res.best.overlap_cells * RES ** 2
    v = judge(a, b, res, rule, reference_area=shared)
    assert v.accepted and v.overlap_fraction == pytest.approx(1.0)


def test_an_ambiguous_refusal_keeps_its_alternatives_for_the_fleet():
    w = aisles()
    a, b = window(w, 0, 240), window(w, 60, 140, frame_x=6.0)
    res = one(a, b, Rigid2D(6.0, 0.0, 0.0))
    v = judge(a, b, res, AcceptRule(rival_mergers=()))
    assert v.refusal.startswith("ambiguous")
    (best, s0), *others = v.alternatives
    assert best == res.best.transform and s0 == res.best.score and others
    assert all(s >= s0 - 0.1 for _, s in others)


def cluttered_room(seed: int) -> np.ndarray:
    """A walled room with 25 random blocks: nothing in it repeats, so every
    placement but the true one scores well below it."""
    rng = np.random.default_rng(seed)
    w = np.full((60, 100), FREE, np.int8)
    w[0, :] = w[-1, :] = OCCUPIED
    w[:, 0] = w[:, -1] = OCCUPIED
    for _ in range(25):
        r, c = rng.integers(4, 52), rng.integers(4, 92)
        h, wide = rng.integers(2, 6), rng.integers(2, 6)
        w[r:r + h, c:c + wide] = OCCUPIED
    return w


def drifted(seed: int, col: int, rows: int, first: int = 10
            ) -> tuple[OccupancyGrid, OccupancyGrid, MergeResult]:
    """Map A, and map B of the same room (its columns from ``first`` on) drifted:
    its columns from ``col`` on are ``rows`` cells off (as a robot's map bends with
    its odometry); the true placement, scored, as the one candidate."""
    w = cluttered_room(seed)
    a, b = window(w, 0, 100), window(w, first, 100, frame_x=3.0)
    states = b.states().copy()
    states[:, col:] = np.roll(states[:, col:], rows, axis=0)
    b = OccupancyGrid.from_states(states, b.resolution, b.origin)
    return a, b, one(a, b, Rigid2D(3.0, 0.0, 0.0))


def test_a_decisive_best_under_the_threshold_is_accepted_with_the_floor():
    a, b, res = drifted(6, 45, 3)
    assert res.best is not None and 0.85 <= res.best.score < 0.95
    v = judge(a, b, res, AcceptRule(rival_mergers=()))
    assert v.accepted and v.refusal == "" and v.threshold == AcceptRule().decisive_floor
    assert v.rival is not None and (1 - v.rival) >= 3 * (1 - res.best.score)
    assert "decisive under the threshold" in v.reason
    # Off, or with the thesis's rule, the threshold alone decides.
    assert not judge(a, b, res, AcceptRule(rival_mergers=(), decisive_floor=0.0)).accepted
    assert not judge(a, b, res, AcceptRule.thesis()).accepted


def test_a_best_under_the_threshold_with_a_close_rival_is_not_reached():
    a, b, res = drifted(5, 45, 5)
    assert res.best is not None and 0.85 <= res.best.score < 0.95
    v = judge(a, b, res, AcceptRule(rival_mergers=()))
    assert not v.accepted and v.refusal == "" and v.threshold == 0.95
    assert "not decisive" in v.reason and "< threshold" in v.reason


def test_under_the_floor_nothing_is_decisive():
    rule = AcceptRule()
    assert rule.decides_below(0.90) and not rule.decides_below(0.84)
    assert not rule.decides_below(0.96)  # at or above the threshold: the usual rule
    assert not AcceptRule(ambiguity=0.0).decides_below(0.9)  # no guards, no margin test
    assert rule.decisive(0.9, None) is None
    assert rule.decisive(0.9, 0.7) == pytest.approx(3.0)
    assert rule.decisive(1.0, 0.9) == pytest.approx(0.1 / 0.005)  # disagreement floored


def test_the_engine_keeps_a_decisive_merge_at_the_floor_while_it_stays_decisive():
    from tests.test_rivals import merge_once

    a, b, res = drifted(6, 45, 3)
    assert res.best is not None
    engine = merge_once(a, b, res.best.transform, rival_mergers=())
    (h,) = engine.tree.hypotheses.values()
    assert h.score < 0.95 and h.threshold == AcceptRule().decisive_floor
    assert any(e.kind == "accept" and "decisive" in e.reason for e in engine.log)
    # The same merge with the threshold alone is rejected as a proposal.
    off = merge_once(a, b, res.best.transform, rival_mergers=(), decisive_floor=0.0)
    assert not off.tree.hypotheses
    assert [e.kind for e in off.rejected.for_pair("A", "B")] == ["proposal"]
    # Its re-judging on grown maps asks it to stay decisive: B grows by 10 columns
    # and its drift with it; the score stays over the floor, the margin is gone.
    worse = drifted(6, 30, 4, first=0)[1]
    engine.update_map("B", worse, 1)
    engine.iterate()
    assert not engine.tree.hypotheses
    assert any(e.kind == "delete" for e in engine.log)


@pytest.mark.parametrize("floor", [AcceptRule().decisive_floor, 0.0])
def test_a_merge_fallen_under_the_threshold_holds_while_the_rule_would_accept_it(floor):
    from tests.test_rivals import merge_once

    a, b, res = drifted(6, 60, 6)
    assert res.best is not None
    engine = merge_once(a, drifted(6, 60, 0)[1], res.best.transform, rival_mergers=(),
                        decisive_floor=floor)
    (h,) = engine.tree.hypotheses.values()
    assert h.score >= 0.95 and h.threshold == 0.95
    # B's map bends with its odometry: the merge falls under the threshold (a
    # retune cannot lift it), where the rule would still accept it fresh.
    engine.update_map("B", b, 1)
    engine.iterate()
    if floor:
        (kept,) = engine.tree.hypotheses.values()
        assert kept.id == h.id and 0.85 <= kept.score < 0.95 and kept.threshold == floor
        assert any(e.kind == "evaluate" and "decisive under the threshold" in e.reason
                   for e in engine.log)
        fresh = judge(a, b, one(a, b, kept.transform), AcceptRule(rival_mergers=()))
        assert fresh.accepted and fresh.threshold == floor
    else:  # the threshold alone decides, as before
        assert not engine.tree.hypotheses
        assert any(e.kind == "delete" and "< threshold" in e.reason for e in engine.log)


@pytest.mark.parametrize("release", [True, False])
def test_a_merge_fallen_under_the_threshold_with_a_close_rival_is_deleted(release):
    from tests.test_rivals import merge_once

    a, b, res = drifted(5, 40, 6)
    assert res.best is not None
    clean = drifted(5, 40, 0)[1]
    engine = merge_once(a, clean, res.best.transform, rival_mergers=(), release_decayed=release)
    (h,) = engine.tree.hypotheses.values()
    engine.update_map("B", b, 1)
    engine.iterate()
    (gone,) = [e for e in engine.log if e.kind == "delete"]
    assert 0.85 <= gone.score < 0.95 and not engine.tree.hypotheses
    # ... as the rule refuses that placement of the pair fresh: not decisive.
    fresh = judge(a, b, one(a, b, gone.transform), AcceptRule(rival_mergers=()))
    assert not fresh.accepted and "not decisive" in fresh.reason
    # Still over the floor, it is not contradicted: a proposal entry, released
    # once B's map fits again (here: straightened by a loop closure of its robot).
    kinds = [e.kind for e in engine.rejected.for_pair("A", "B")]
    assert kinds == (["proposal"] if release else ["deleted"])
    engine.update_map("B", clean, 2)
    events = list(engine.iterate())
    if release:
        assert [e.kind for e in events if e.kind in ("release", "accept")] == ["release", "accept"]
        assert len(engine.tree.hypotheses) == 1
    else:  # the thesis's rule: a deleted placement is never proposed again
        assert not engine.tree.hypotheses


def test_a_merge_fallen_under_the_floor_leaves_a_deleted_entry():
    from tests.test_rivals import merge_once

    a, b, res = drifted(6, 60, 0)
    assert res.best is not None
    engine = merge_once(a, b, res.best.transform, rival_mergers=())
    engine.update_map("B", drifted(6, 15, 15, first=0)[1], 1)  # bent far: under the floor
    engine.iterate()
    (gone,) = [e for e in engine.log if e.kind == "delete"]
    assert gone.score < 0.85
    assert [e.kind for e in engine.rejected.for_pair("A", "B")] == ["deleted"]


def test_a_fallen_merge_is_judged_when_time_allows_not_deleted_for_want_of_it():
    from tests.test_rivals import merge_once

    a, b, res = drifted(6, 60, 6)
    assert res.best is not None
    engine = merge_once(a, drifted(6, 60, 0)[1], res.best.transform, rival_mergers=())
    (h,) = engine.tree.hypotheses.values()
    engine.update_map("B", b, 1)
    # The caller wants the iteration over: judging the fallen merge costs a local
    # merge, so it waits (neither deleted nor held yet) ...
    engine.iterate(should_stop=lambda: True)
    assert h.id in engine.tree.hypotheses and h.threshold == 0.95
    assert not any(e.kind == "delete" for e in engine.log)
    # ... and is judged in the next iteration, as without a budget.
    engine.iterate()
    (kept,) = engine.tree.hypotheses.values()
    assert kept.id == h.id and kept.threshold == AcceptRule().decisive_floor


# -- session 9: how much evidence a score rests on (issue 13) ---------------------------
def room_with_a_stub() -> tuple[OccupancyGrid, OccupancyGrid]:
    """A hall (A) and a view of its middle (B) whose only wall is a 1 m stub."""
    w = np.full((60, 120), FREE, np.int8)
    w[0, :] = w[-1, :] = OCCUPIED
    w[:, 0] = w[:, -1] = OCCUPIED
    w[30, 55:65] = OCCUPIED  # 10 cells of 0.1 m
    a = OccupancyGrid.from_states(w, RES, Rigid2D(0.0, 0.0, 0.0))
    b = OccupancyGrid.from_states(np.ascontiguousarray(w[22:38, 50:70]), RES,
                                  Rigid2D(50 * RES, 22 * RES, 0.0))
    return a, b


def test_a_perfect_fit_on_a_metre_of_wall_is_refused():
    a, b = room_with_a_stub()
    res = one(a, b, Rigid2D.identity())
    assert res.best is not None and res.best.score > 0.99
    rule = AcceptRule(probe_rivals=False, rival_mergers=(), min_constraint=0.0)
    v = judge(a, b, res, rule)
    assert not v.accepted and "walls shared 1.0 m < 2 m" in v.refusal
    assert judge(a, b, res, AcceptRule(probe_rivals=False, rival_mergers=(), min_constraint=0.0,
                                       min_shared_walls=0.5)).accepted
    assert judge(a, b, res, AcceptRule.thesis()).accepted  # the bare threshold takes it


def test_shared_walls_are_metres_of_wall_whatever_the_resolutions():
    w = symmetric_room()
    a, fine = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    coarse = OccupancyGrid.from_states(np.ascontiguousarray(fine.states()[::2, ::2]), 2 * RES,
                                       fine.origin)
    t = Rigid2D(3.0, 0.0, 0.0)
    opts = MergeOptions()
    m_fine = shared_walls(opts.evaluator(a, fine).evaluate(t), a.resolution, fine.resolution)
    m_coarse = shared_walls(opts.evaluator(a, coarse).evaluate(t), a.resolution,
                            coarse.resolution)
    # every occupied cell, at 0.1 m a cell: the room's outline (25.6 m) and its two
    # filled blocks (21.6 m: a filled obstacle counts as its cells of wall)
    assert m_fine == pytest.approx(np.count_nonzero(w == OCCUPIED) * RES)
    assert m_coarse == pytest.approx(m_fine, rel=0.25)


def test_evalim_reports_the_cells_behind_each_similarity():
    w = asymmetric_room()
    a = window(w, 0, 80)
    r = MergeOptions().evaluator(a, a).evaluate(Rigid2D.identity())
    occ, free = int(np.count_nonzero(a.states() == OCCUPIED)), int(np.count_nonzero(a.states() == FREE))
    assert r.compared == (occ, occ, free, free)


@pytest.mark.parametrize("walls, merged", [(2.0, False), (0.0, True)])
def test_the_engine_waits_for_walls_to_rest_a_merge_on(walls, merged):
    from tests.test_rivals import merge_once

    a, b = room_with_a_stub()
    eng = merge_once(a, b, Rigid2D.identity(), min_constraint=0.0, probe_rivals=False,
                     rival_mergers=(), min_shared_walls=walls)
    assert bool(eng.tree.hypotheses) == merged
    if not merged:  # refused for now, not rejected: tried again when the maps grow
        fail = [e for e in eng.log if e.kind == "fail"]
        assert fail and "walls shared 1.0 m < 2 m" in fail[-1].reason
        assert not eng.rejected.transforms_for("A", "B")
