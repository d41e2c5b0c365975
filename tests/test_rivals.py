"""Rival probes of the engine's ambiguity guard (remmerg.local_merging.rivals) and the re-check
refinement: a one-placement merger's wrong merge in a repetitive or symmetric
world is refused; a right merge that drifts a cell is kept, not deleted."""

from __future__ import annotations

import math

import numpy as np
import pytest

from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.local_merging.evalim import PairEvaluator
from remmerg.local_merging.local_merger import Candidate, LocalMerger, MergeOptions, MergeResult
from remmerg.local_merging.rivals import half_turn, overlap_centroid, repeat_vectors
from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid
from remmerg.maps.transform import Rigid2D

RES = 0.1
PERIOD = 40  # cells between shelves


def aisles() -> np.ndarray:
    """A hall of identical aisles: shelves every PERIOD cells, walls all round."""
    w = np.full((60, 240), FREE, np.int8)
    w[0, :] = w[-1, :] = OCCUPIED
    w[:, 0] = w[:, -1] = OCCUPIED
    for c in range(20, 240, PERIOD):
        w[8:52, c:c + 3] = OCCUPIED
    return w


def symmetric_room() -> np.ndarray:
    """A room that looks the same after a half-turn about its centre."""
    w = np.full((50, 80), FREE, np.int8)
    w[0, :] = w[-1, :] = OCCUPIED
    w[:, 0] = w[:, -1] = OCCUPIED
    w[10:16, 12:30] = OCCUPIED
    w[34:40, 50:68] = OCCUPIED  # the first block turned by pi about the centre
    return w


def asymmetric_room() -> np.ndarray:
    """The symmetric room with a big cupboard in its left half only."""
    w = symmetric_room()
    w[24:46, 4:30] = OCCUPIED
    return w


def window(w: np.ndarray, c0: int, c1: int, frame_x: float = 0.0) -> OccupancyGrid:
    """World columns [c0, c1) in a robot frame whose origin is ``frame_x`` metres
    along x from the world's (so the true transform is a pure shift)."""
    return OccupancyGrid.from_states(np.ascontiguousarray(w[:, c0:c1]), RES,
                                     Rigid2D(c0 * RES - frame_x, 0.0, 0.0))


class OneShotMerger(LocalMerger):
    """Returns exactly one placement, as feature matching + RANSAC does."""

    name = "oneshot"

    def __init__(self, t: Rigid2D) -> None:
        self.t = t

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid, options: MergeOptions):
        return [Candidate.scored(self.t, options.evaluator(a, b).evaluate(self.t), self.name)]


def merge_once(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D, **kw: object) -> Engine:
    engine = Engine(EngineParams(merger="oneshot", accept_overlap=0.0, **kw),  # type: ignore[arg-type]
                    OneShotMerger(t))
    engine.update_map("A", a, 0)
    engine.update_map("B", b, 0)
    engine.iterate()
    return engine


def test_repeat_vectors_find_the_aisle_period():
    vecs = repeat_vectors(window(aisles(), 0, 240), 2, min_dist=1.0)
    assert vecs, "a periodic hall has repeat vectors"
    lengths = sorted(abs(float(v[0])) for v in vecs)
    assert abs(lengths[0] - PERIOD * RES) <= 2 * RES
    assert all(abs(float(v[1])) <= 2 * RES for v in vecs)  # along the row of aisles


def test_half_turn_is_a_rotation_by_pi_about_the_pivot():
    t = Rigid2D(1.0, 2.0, 0.3)
    pivot = np.array([4.0, -1.0])
    h = half_turn(t, pivot)
    p = np.array([[0.5, 0.5]])
    assert np.allclose(h.apply(p)[0], 2 * pivot - t.apply(p)[0])
    assert math.isclose(abs(math.remainder(h.yaw - t.yaw, 2 * math.pi)), math.pi)


def test_overlap_centroid_is_none_without_overlap():
    a, b = window(aisles(), 0, 100), window(aisles(), 0, 100)
    assert overlap_centroid(a, b, Rigid2D(500.0, 0.0, 0.0)) is None
    c = overlap_centroid(a, b, Rigid2D.identity())
    assert c is not None and np.allclose(c, [5.0, 3.0], atol=0.2)


@pytest.mark.parametrize("probe, accepted", [(True, False), (False, True)])
def test_a_shift_by_one_aisle_is_refused(probe, accepted):
    # B sees aisles 2-4 of the hall; the merger places it one aisle off. The truth
    # scores as well, but the merger never offered it as a rival.
    w = aisles()
    a, b = window(w, 0, 240), window(w, 60, 140, frame_x=6.0)
    truth = Rigid2D(6.0, 0.0, 0.0)
    wrong = Rigid2D(PERIOD * RES, 0.0, 0.0) @ truth
    ev = PairEvaluator(a, b)
    assert ev.evaluate(wrong).score >= 0.95 and ev.evaluate(truth).score >= 0.95
    engine = merge_once(a, b, wrong, probe_rivals=probe, rival_mergers=())
    assert (engine.summary()["largest"] == 2) == accepted
    if not accepted:
        fail = [e for e in engine.log if e.kind == "fail"][-1]
        assert "ambiguous" in fail.reason
        assert len(engine.rejected) == 0  # refused, not evidence against it


@pytest.mark.parametrize("probe, accepted", [(True, False), (False, True)])
def test_a_half_turn_in_a_symmetric_room_is_refused(probe, accepted):
    w = symmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    truth = Rigid2D(3.0, 0.0, 0.0)
    flipped = half_turn(truth, np.array([4.0, 2.5]))
    ev = PairEvaluator(a, b)
    assert ev.evaluate(flipped).score >= 0.95
    engine = merge_once(a, b, flipped, probe_rivals=probe, rival_mergers=())
    assert (engine.summary()["largest"] == 2) == accepted


def test_a_unique_placement_is_still_accepted_with_probes():
    w = asymmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    engine = merge_once(a, b, Rigid2D(3.0, 0.0, 0.0), rival_mergers=())
    assert engine.summary()["largest"] == 2


@pytest.mark.parametrize("refine, kept", [(True, True), (False, False)])
def test_a_right_merge_that_drifts_is_retuned_not_deleted(refine, kept):
    w = asymmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    engine = merge_once(a, b, Rigid2D(3.0, 0.0, 0.0), rival_mergers=(), recheck_refine=refine)
    assert engine.summary()["largest"] == 2
    # B's new map is the same room seen 6 cells further along x (odometry drift):
    # the old transform scores 0.92 now, 2-3 cells of retuning bring it back over 0.95.
    engine.update_map("B", window(w, 0, 80, frame_x=3.0 - 6 * RES), 1)
    events = engine.iterate()
    assert any(e.kind == ("evaluate" if kept else "delete") for e in events)
    assert (engine.summary()["largest"] == 2) == kept
    if kept:
        h = next(iter(engine.tree.hypotheses.values()))
        assert h.score >= 0.95
        assert h.transform.close_to(Rigid2D(3.0 - 6 * RES, 0.0, 0.0), dist=4 * RES,
                                    angle=math.radians(1.0))


def test_rival_mergers_given_as_text_are_names_not_letters():
    assert EngineParams(rival_mergers="hough").rival_mergers == ("hough",)  # type: ignore[arg-type]
    assert EngineParams(rival_mergers="hough, features").rival_mergers == ("hough", "features")  # type: ignore[arg-type]
    assert EngineParams(rival_mergers="").rival_mergers == ()  # type: ignore[arg-type]


def test_params_round_trip_keeps_rival_mergers_a_tuple():
    p = EngineParams.from_dict({**EngineParams().to_dict(), "rival_mergers": ["hough"]})
    assert p.rival_mergers == ("hough",) and p == EngineParams(rival_mergers=("hough",))


def test_a_second_opinion_merger_supplies_the_rival():
    # Probes off: Hough's candidates hold the other aisles, so the shift is refused.
    w = aisles()
    a, b = window(w, 0, 240), window(w, 60, 140, frame_x=6.0)
    wrong = Rigid2D(PERIOD * RES, 0.0, 0.0) @ Rigid2D(6.0, 0.0, 0.0)
    asked = merge_once(a, b, wrong, probe_rivals=False, rival_mergers=("hough",))
    assert asked.summary()["largest"] == 1
    assert "ambiguous" in [e for e in asked.log if e.kind == "fail"][-1].reason


def test_merge_result_without_candidates_is_not_probed():
    class Nothing(LocalMerger):
        name = "nothing"

        def _propose(self, a, b, options):
            return MergeResult((), "nothing here", self.name)

    w = aisles()
    engine = Engine(EngineParams(merger="nothing"), Nothing())
    engine.update_map("A", window(w, 0, 240), 0)
    engine.update_map("B", window(w, 60, 140), 0)
    events = engine.iterate()
    assert events[-1].kind == "fail" and "nothing here" in events[-1].reason


def test_other_fits_find_the_neighbouring_aisles():
    # B (aisles 2-4 of the hall) placed one aisle off; among its strongest other
    # fits on A are one aisle back (the truth) and one aisle on, along the row.
    from remmerg.local_merging.rivals import other_fits

    w = aisles()
    a, b = window(w, 0, 240), window(w, 60, 140, frame_x=6.0)
    wrong = Rigid2D(PERIOD * RES, 0.0, 0.0) @ Rigid2D(6.0, 0.0, 0.0)
    fits = other_fits(a, b, wrong, 3, min_dist=1.0)
    steps = {round(float(v[0]) / (PERIOD * RES)) for v in fits}
    assert {-1, 1} <= steps
    assert all(abs(float(v[1])) <= 3 * RES for v in fits)
    assert other_fits(a, b, wrong, 0, min_dist=1.0) == []
    assert other_fits(a, b, Rigid2D(500.0, 0.0, 0.0), 3, min_dist=1.0) == []  # far off A


def test_the_other_fits_probe_scores_the_truth_as_the_rival():
    from remmerg.local_merging.acceptance import AcceptRule, probe_score

    w = aisles()
    a, b = window(w, 0, 240), window(w, 60, 140, frame_x=6.0)
    wrong = Rigid2D(PERIOD * RES, 0.0, 0.0) @ Rigid2D(6.0, 0.0, 0.0)
    ev = PairEvaluator(a, b).evaluate
    score = ev(wrong).score
    rival = probe_score(ev, a, b, wrong, score, AcceptRule(probe_periods=0, probe_fits=3),
                        lambda r: True)
    assert rival is not None and rival >= score - 0.05


class FirstLookMerger(LocalMerger):
    """Offers only ``first`` on its first call, then ``first`` and ``later``: the
    rival a merge's first look missed."""

    name = "firstlook"

    def __init__(self, first: Rigid2D, later: Rigid2D) -> None:
        self.first, self.later, self.calls = first, later, 0

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid, options: MergeOptions):
        self.calls += 1
        ev = options.evaluator(a, b).evaluate
        ts = [self.first] if self.calls == 1 else [self.first, self.later]
        return [Candidate.scored(t, ev(t), self.name) for t in ts]


@pytest.mark.parametrize("grow, kept", [(0.05, False), (0.0, True)])
def test_a_merge_found_ambiguous_on_grown_maps_is_dropped_not_condemned(grow, kept):
    from remmerg.global_merging.tree import PROPOSAL

    w = aisles()
    a = window(w, 0, 240)
    truth = Rigid2D(6.0, 0.0, 0.0)
    wrong = Rigid2D(PERIOD * RES, 0.0, 0.0) @ truth
    engine = Engine(EngineParams(merger="firstlook", probe_rivals=False, accept_overlap=0.0,
                                 rival_mergers=(),
                                 recheck_guard=grow), FirstLookMerger(wrong, truth))
    engine.update_map("A", a, 0)
    engine.update_map("B", window(w, 60, 140, frame_x=6.0), 0)
    engine.iterate()
    assert engine.summary()["largest"] == 2  # accepted on the first look
    # What was judged on which data survives a save and load.
    from remmerg.codec.state import pack_state, unpack_state

    again = unpack_state(pack_state(engine), engine.merger)
    assert again._judged == engine._judged and again._judged
    engine.update_map("B", window(w, 60, 160, frame_x=6.0), 1)  # known cells of both: +6 %
    events = engine.iterate()
    assert (engine.summary()["largest"] == 2) == kept
    if not kept:
        gone = [e for e in events if e.kind == "delete"]
        assert gone and "refused on new map data: ambiguous" in gone[0].reason
        assert [e.kind for e in engine.rejected.for_pair("A", "B")] == [PROPOSAL]
        # The merger now skips the dropped placement, but it still rivals the truth.
        fails = [e for e in events if e.kind == "fail"]
        assert fails and "ambiguous" in fails[-1].reason
