"""The degeneracy test of a merge (remmerg.local_merging.constraint) and its place in the
acceptance rule: an overlap whose shared walls all run one way (a stretch of
corridor) does not pin the placement and is refused until the maps grow."""

from __future__ import annotations

import math

import numpy as np
import pytest

from remmerg.local_merging.acceptance import AcceptRule, judge
from remmerg.local_merging.constraint import constraint_ratio
from remmerg.local_merging.local_merger import Candidate, MergeOptions, MergeResult
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.maps.transform import Rigid2D
from tests.test_rivals import OneShotMerger

RES = 0.1


def corridor(junction: bool = False) -> np.ndarray:
    """A long corridor (walls on rows 10 and 30) with pillars every 25 cells on
    its lower wall; with ``junction``, a side corridor leaves it upwards at
    columns 140-160. Everything else is unknown, as in a robot's map."""
    w = np.full((80, 300), UNKNOWN, np.int8)
    w[11:30, :] = FREE
    w[10, :] = w[30, :] = OCCUPIED
    for c in range(5, 300, 25):
        w[11:13, c:c + 2] = OCCUPIED
    if junction:
        w[30:70, 140:161] = FREE
        w[30, 141:160] = FREE
        w[30:70, 140] = w[30:70, 160] = OCCUPIED
        w[70, 140:161] = OCCUPIED
    return w


def window(w: np.ndarray, c0: int, c1: int, frame: Rigid2D) -> OccupancyGrid:
    """World columns [c0, c1), in a robot frame placed at ``frame`` in the world."""
    origin = frame.inverse() @ Rigid2D(c0 * RES, 0.0, 0.0)
    return OccupancyGrid.from_states(np.ascontiguousarray(w[:, c0:c1]), RES, origin)


FRAME_B = Rigid2D(4.0, -2.0, math.radians(30.0))


def pair(junction: bool) -> tuple[OccupancyGrid, OccupancyGrid, Rigid2D]:
    """A sees columns 0-190, B columns 110-300 (B's frame turned 30 degrees); the
    true transform places B in A."""
    w = corridor(junction)
    a = window(w, 0, 190, Rigid2D.identity())
    b = window(w, 110, 300, FRAME_B)
    return a, b, FRAME_B


def one(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D) -> MergeResult:
    return MergeResult((Candidate.scored(t, MergeOptions().evaluator(a, b).evaluate(t), "x"),))


def test_a_corridor_overlap_is_degenerate_and_a_junction_pins_it():
    a, b, truth = pair(junction=False)
    ratio, matched = constraint_ratio(a, b, truth)
    assert matched > 100 and ratio < 0.1
    a, b, truth = pair(junction=True)
    ratio_j, matched_j = constraint_ratio(a, b, truth)
    assert matched_j > matched and ratio_j > 0.3


def test_the_ratio_does_not_depend_on_the_frames():
    w = corridor(junction=True)
    a = window(w, 0, 190, Rigid2D.identity())
    ratios = []
    for yaw in (0.0, 30.0, 135.0):
        frame = Rigid2D(1.0, 2.0, math.radians(yaw))
        ratios.append(constraint_ratio(a, window(w, 110, 300, frame), frame)[0])
    assert max(ratios) - min(ratios) < 0.1


def test_no_shared_wall_gives_zero():
    a, b, truth = pair(junction=True)
    far = Rigid2D(100.0, 100.0, 0.0) @ truth
    assert constraint_ratio(a, b, far) == (0.0, 0)
    empty = OccupancyGrid.from_states(np.full((5, 5), FREE, np.int8), RES)
    assert constraint_ratio(a, empty, truth) == (0.0, 0)


def test_the_rule_refuses_a_degenerate_overlap_and_accepts_a_pinned_one():
    rule = AcceptRule(probe_rivals=False, rival_mergers=())  # the constraint test alone
    a, b, truth = pair(junction=False)
    v = judge(a, b, one(a, b, truth), rule)
    assert v.score is not None and v.score >= 0.95
    assert not v.accepted and v.refusal.startswith("degenerate overlap")
    assert "one direction only" in v.reason
    a, b, truth = pair(junction=True)
    v = judge(a, b, one(a, b, truth), rule)
    assert v.accepted and "constraint" in v.note


@pytest.mark.parametrize("rule", [AcceptRule.thesis(),
                                  AcceptRule(probe_rivals=False, rival_mergers=(),
                                             min_constraint=0.0)])
def test_without_the_test_the_corridor_merge_passes(rule: AcceptRule):
    a, b, truth = pair(junction=False)
    assert judge(a, b, one(a, b, truth), rule).accepted


def test_the_engine_waits_for_the_junction_then_merges():
    from remmerg.global_merging.engine import Engine, EngineParams

    early_a, early_b, truth = pair(junction=False)
    params = EngineParams(merger="oneshot", probe_rivals=False, rival_mergers=())
    engine = Engine(params, OneShotMerger(truth))
    engine.update_map("A", early_a, 0)
    engine.update_map("B", early_b, 0)
    events = engine.iterate()
    assert not engine.tree.hypotheses
    assert any("degenerate overlap" in (e.reason or "") for e in events)
    late_a, late_b, _ = pair(junction=True)
    engine.update_map("A", late_a, 1)
    engine.update_map("B", late_b, 1)
    for _ in range(3):
        engine.iterate()
        if engine.tree.hypotheses:
            break
    (h,) = engine.tree.hypotheses.values()
    assert h.transform.close_to(truth, dist=0.05, angle=0.01)


def test_component_merging_applies_the_same_test():
    from remmerg.global_merging.engine import Engine, EngineParams
    from tests.test_engine import SmallOnlyMerger, deadlocked

    # (part_merging off: a merge through the pair B, C alone is judged as that pair
    # is, with the slide search, which finds it pinned: tests/test_engine.py)
    engine = deadlocked(Engine(EngineParams(merger="small", min_overlap=700, component_merging=True,
                                            part_merging=False), SmallOnlyMerger()))
    events = [e for _ in range(6) for e in engine.iterate()]
    assert engine.summary()["largest"] == 2
    assert any(e.kind == "fail" and (e.merger or "").endswith("+component")
               and "degenerate overlap" in (e.reason or "") for e in events)


# -- corners, junctions, doorways and dead ends pin a placement (issue 13) -----------
def open_corridor(feature: str) -> np.ndarray:
    """A bare corridor (walls on rows 10 and 30, no pillars) with one feature."""
    w = np.full((80, 300), UNKNOWN, np.int8)
    w[11:30, :] = FREE
    w[10, :] = w[30, :] = OCCUPIED
    if feature == "doorway":  # a 1 m door in the upper wall, the room behind it seen
        w[30, 150:160] = FREE
        w[31:60, 130:180] = FREE
        w[60, 129:181] = OCCUPIED
        w[30:61, 129] = w[30:61, 180] = OCCUPIED
        w[30, 150:160] = FREE
    elif feature == "corner":  # the corridor turns up at column 240 and ends there
        w[11:30, 241:] = UNKNOWN
        w[10:31, 241] = OCCUPIED
        w[30, 221:241] = FREE
        w[30:75, 221:241] = FREE
        w[30:75, 220] = w[10:75, 241] = OCCUPIED
        w[30, 220] = OCCUPIED
    elif feature == "dead end":  # a wall across the corridor at column 250
        w[11:30, 250] = OCCUPIED
        w[11:30, 251:] = UNKNOWN
    return w


@pytest.mark.parametrize("feature", ["doorway", "corner", "dead end"])
def test_an_overlap_holding_a_corner_a_doorway_or_a_dead_end_is_not_refused(feature):
    w = open_corridor(feature)
    a, b = window(w, 0, 270, Rigid2D.identity()), window(w, 110, 300, FRAME_B)
    v = judge(a, b, one(a, b, FRAME_B), AcceptRule(probe_rivals=False, rival_mergers=()))
    assert v.score is not None and v.score >= 0.95
    assert v.accepted, v.reason


def test_a_bare_corridor_is_refused_because_sliding_along_it_fits_as_well():
    w = open_corridor("none")
    a, b = window(w, 0, 190, Rigid2D.identity()), window(w, 110, 300, FRAME_B)
    v = judge(a, b, one(a, b, FRAME_B), AcceptRule(probe_rivals=False, rival_mergers=()))
    assert not v.accepted and "a slide of" in v.refusal
    # without the slide search the ratio alone refuses it, as before session 4
    v = judge(a, b, one(a, b, FRAME_B),
              AcceptRule(probe_rivals=False, rival_mergers=(), slide_search=False))
    assert not v.accepted and "slide" not in v.refusal


def test_the_weak_axis_runs_along_the_shared_walls_in_the_first_maps_frame():
    from remmerg.local_merging.constraint import constraint_axes

    w = open_corridor("none")
    for yaw in (0.0, 40.0, 120.0):
        frame = Rigid2D(1.0, -2.0, math.radians(yaw))
        a = window(w, 0, 190, frame)  # A's own frame turned: the corridor runs at -yaw
        b = window(w, 110, 300, FRAME_B)
        t = frame.inverse() @ FRAME_B
        ratio, _, axis = constraint_axes(a, b, t)
        along = np.array([math.cos(-math.radians(yaw)), math.sin(-math.radians(yaw))])
        assert ratio < 0.05 and abs(float(axis @ along)) > 0.99, yaw
