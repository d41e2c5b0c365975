"""The part-by-part score (remmerg.local_merging.flex) and the rule's use of it: a
drifted map of a repeating hall, placed right, scores near 1 part by part where
the rigid score is lowered by the drift; a placement one bay off gains nothing;
a half-turn symmetry stays ambiguous (no part tells it apart)."""

from __future__ import annotations

import numpy as np
import pytest

from remmerg.local_merging.acceptance import AcceptRule, judge, settle_part_by_part
from remmerg.local_merging.evalim import PairEvaluator
from remmerg.local_merging.flex import flex_score, tiles
from remmerg.local_merging.local_merger import Candidate, MergeResult
from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid
from remmerg.maps.transform import Rigid2D

RES = 0.05
PERIOD = 60  # cells between pillars (3 m)


def hall() -> np.ndarray:
    """A corridor of identical pillar bays with one doorway niche (its unique part)."""
    w = np.full((80, 600), FREE, np.int8)
    w[0, :] = w[-1, :] = OCCUPIED
    w[:, 0] = w[:, -1] = OCCUPIED
    for c in range(30, 600, PERIOD):
        w[20:24, c:c + 4] = OCCUPIED
        w[56:60, c:c + 4] = OCCUPIED
    w[0:1, 250:290] = FREE  # the doorway: an opening in the wall and a room behind it
    return np.vstack([np.full((30, 600), OCCUPIED, np.int8), w]).astype(np.int8)


def world() -> np.ndarray:
    w = hall()
    w[1:29, 1:249] = OCCUPIED  # solid beside the room
    w[1:29, 291:599] = OCCUPIED
    w[1:29, 250:290] = FREE
    w[0, :] = OCCUPIED
    return w


def grid(states: np.ndarray, x0: float = 0.0) -> OccupancyGrid:
    return OccupancyGrid.from_states(np.ascontiguousarray(states), RES, Rigid2D(x0, 0.0, 0.0))


def drifted(states: np.ndarray, kink: int) -> np.ndarray:
    """The map as a drifting robot makes it: its right half ``kink`` cells lower."""
    out = states.copy()
    half = states.shape[1] // 2
    out[:, half:] = np.roll(states[:, half:], kink, axis=0)
    return out


@pytest.fixture(scope="module")
def pair():
    w = world()
    a = grid(w[:, 0:420])
    b = grid(drifted(w[:, 150:600], 5), 150 * RES)  # b's frame: the world's (truth identity)
    return a, b, PairEvaluator(a, b)


def test_one_part_without_correction_is_evalim():
    w = world()
    a, b = grid(w[:, 0:400]), grid(w[:, 100:500], 5.0)
    ev = PairEvaluator(a, b)
    for t in (Rigid2D.identity(), Rigid2D(0.3, -0.2, 0.02)):
        flex = flex_score(ev, t, [b], radius_cells=0, yaw_deg=0.0)
        assert flex.score == pytest.approx(ev.evaluate(t).score, abs=1e-9)
        assert flex.tiles == 1


def test_with_b_shares_the_first_map_and_scores_as_a_fresh_evaluator(pair):
    a, b, ev = pair
    part = tiles(b)[3]
    t = Rigid2D(0.1, 0.05, 0.01)
    assert ev.with_b(part).evaluate(t) == PairEvaluator(a, part).evaluate(t)
    with pytest.raises(ValueError):
        ev.with_b(OccupancyGrid.from_states(part.states(), 2 * RES, part.origin))


def test_drift_is_absorbed_part_by_part_and_a_bay_off_is_not(pair):
    a, b, ev = pair
    truth, bay = Rigid2D.identity(), Rigid2D(PERIOD * RES, 0.0, 0.0)
    rigid = ev.evaluate(truth).score
    right, off = flex_score(ev, truth), flex_score(ev, bay)
    # the drift's disagreement mostly gone; a bay off keeps far more than 3x it
    assert 1.0 - right.score < (1.0 - rigid) / 5 and right.score > 0.98
    assert 1.0 - off.score > 3 * (1.0 - right.score)
    # The rule's settling: the right best against a bay off settles; the bay off
    # as the best does not.
    rule = AcceptRule()
    assert settle_part_by_part(a, b, [(truth, rigid), (bay, 0.9)], rule).startswith(
        "settled part by part")
    assert settle_part_by_part(a, b, [(bay, 0.9), (truth, rigid)], rule) == ""


def test_a_half_turn_symmetry_is_not_settled():
    from remmerg.local_merging.rivals import half_turn
    from tests.test_rivals import symmetric_room, window

    w = symmetric_room()
    a, b = window(w, 0, 80), window(w, 0, 80, frame_x=3.0)
    truth = Rigid2D(3.0, 0.0, 0.0)
    turn = half_turn(truth, np.array([4.0, 2.5]))
    ev = PairEvaluator(a, b)
    cands = tuple(Candidate.scored(t, ev.evaluate(t), "test") for t in (truth, turn))
    for flex in (True, False):
        v = judge(a, b, MergeResult(cands, merger="test"), AcceptRule(flex_parts=flex))
        assert not v.accepted and v.refusal.startswith("ambiguous")
