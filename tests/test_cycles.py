"""Settling refused merges by loop consistency (remmerg.global_merging.cycles, issue 13)."""

from __future__ import annotations

import math

import numpy as np
from test_engine import STAGES, TRUTH, ScriptedMerger, crop, world

from remmerg.codec.state import pack_state, unpack_state
from remmerg.global_merging.cycles import Pending, gap, item_edges, settle
from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.global_merging.tree import DELETED
from remmerg.maps.transform import Rigid2D

X_Y = Rigid2D(4.0, 1.0, 0.3)
Y_Z = Rigid2D(-2.0, 3.0, -1.1)
X_Z = X_Y @ Y_Z
SHIFT = Rigid2D(5.0, 0.0, 0.0)  # a corridor period
CENTRE = {k: np.zeros(2) for k in "XYZ"}


def close(t1: Rigid2D, t2: Rigid2D) -> bool:
    d, a = gap(t1, t2, np.zeros(2))
    return d < 1e-6 and a < 1e-9


def test_the_one_combination_that_closes_the_loop_is_found():
    edges = {("X", "Y"): [SHIFT @ X_Y, X_Y], ("Y", "Z"): [Y_Z, SHIFT @ Y_Z],
             ("X", "Z"): [SHIFT.inverse() @ X_Z, X_Z]}
    (c,) = settle(edges, CENTRE, dist=0.3, angle=math.radians(5))
    assert (c.x, c.y, c.z) == ("X", "Y", "Z")
    assert close(c.xy, X_Y) and close(c.yz, Y_Z) and close(c.xz, X_Z)


def test_a_symmetric_world_that_closes_two_ways_decides_nothing():
    # Every pair may be shifted by the same period seen from X: (S T_xy, T_yz,
    # S T_xz) closes as well as the truth does. The fleet cannot tell either.
    edges = {("X", "Y"): [X_Y, SHIFT @ X_Y], ("Y", "Z"): [Y_Z],
             ("X", "Z"): [X_Z, SHIFT @ X_Z]}
    assert settle(edges, CENTRE, dist=0.3, angle=math.radians(5)) == []


def test_two_loops_that_place_a_pair_differently_decide_neither():
    w_x = Rigid2D(1.0, -6.0, 2.0)
    edges = {("X", "Y"): [X_Y, SHIFT @ X_Y], ("Y", "Z"): [Y_Z], ("X", "Z"): [X_Z],
             # a second loop through W that closes on the shifted X-Y placement
             ("W", "X"): [w_x], ("W", "Y"): [w_x @ SHIFT @ X_Y]}
    found = settle(edges, {**CENTRE, "W": np.zeros(2)}, dist=0.3, angle=math.radians(5))
    assert all(("X", "Y") not in ((c.x, c.y), (c.y, c.z), (c.x, c.z)) for c in found)
    assert found == []


def test_drift_within_the_tolerance_still_closes():
    drift = Rigid2D(0.1, -0.1, math.radians(1.0))
    edges = {("X", "Y"): [X_Y], ("Y", "Z"): [Y_Z], ("X", "Z"): [drift @ X_Z, SHIFT @ X_Z]}
    (c,) = settle(edges, CENTRE, dist=0.3, angle=math.radians(5))
    assert close(c.xz, drift @ X_Z) and 0 < c.error < 0.3


def test_pending_placements_are_read_through_the_items_trees():
    # Map a sits at pose pa in item X, b at pb in item Y; a placement t of b in a
    # is pa t pb^-1 of Y in X. Pairs inside one item are skipped.
    pa, pb, t = Rigid2D(1.0, 2.0, 0.5), Rigid2D(-3.0, 0.5, -0.2), Rigid2D(0.5, 0.5, 0.1)
    owner, pose = {"a": "X", "b": "Y", "c": "X"}, {"a": pa, "b": pb, "c": Rigid2D.identity()}
    edges = item_edges([Pending("a", "b", ((t, 0.97),)), Pending("a", "c", ((t, 0.96),))],
                       owner, pose)
    assert list(edges) == [("X", "Y")]
    assert close(edges["X", "Y"][0], pa @ t @ pb.inverse())
    # the same evidence stored the other way round reads the same
    flipped = item_edges([Pending("b", "a", ((t.inverse(), 0.97),))], owner, pose)
    assert close(flipped["X", "Y"][0], edges["X", "Y"][0])
    p = Pending("b", "a", ((t, 0.9), (SHIFT, 0.89)), 3, "ambiguous")
    assert Pending.from_dict(p.to_dict()) == p
    assert p.oriented().left == "a" and close(p.oriented().placements[0][0], t.inverse())


def true_rel(a: str, b: str) -> Rigid2D:
    return TRUTH[a].inverse() @ TRUTH[b]


def refused_fleet() -> Engine:
    """The test world's final maps, with every pair refused earlier as ambiguous
    between the truth and a wrong placement (the pending evidence)."""
    eng = Engine(EngineParams(merger="scripted"), merger=ScriptedMerger())
    for name, (c0, c1) in STAGES[2].items():
        eng.update_map(name, crop(name, c0, c1), 2)
    # Each pair's wrong placement is wrong its own way (one room over, a slide, a
    # turn): only the true placements compose into a closed loop.
    wrong = {"AB": Rigid2D(2.5, 0.0, 0.0), "BC": Rigid2D(0.0, -1.0, 0.4),
             "AC": Rigid2D(-1.5, 0.8, 0.0)}
    for a, b, right_first in (("A", "B", False), ("B", "C", True), ("A", "C", False)):
        t, w = true_rel(a, b), wrong[a + b] @ true_rel(a, b)
        alts = ((t, 0.99), (w, 0.98)) if right_first else ((w, 0.99), (t, 0.98))
        p = Pending(a, b, alts, 0, "ambiguous")
        eng._alternatives[p.key()] = p
    return eng


def test_the_engine_accepts_a_closed_loop_and_places_every_map_right():
    eng = refused_fleet()
    events = eng.iterate()
    accepts = [e for e in events if e.kind == "accept"]
    assert len(accepts) == 2 and all(e.merger == "cycle" for e in accepts)
    assert "closes a loop" in accepts[0].reason
    s = eng.summary()
    assert s["largest"] == 3
    (root,) = s["roots"]
    ref = eng.tree.leftmost(root)
    for m, p in s["maps"].items():
        want = true_rel(ref, m)
        assert gap(Rigid2D(p["x"], p["y"], p["yaw"]), want, np.zeros(2))[0] < 0.11, m
    # the evidence survives a restart
    again = unpack_state(pack_state(eng), merger=ScriptedMerger())
    assert again._support == eng._support


def test_a_loop_closed_merge_is_undone_by_new_evidence_and_not_made_again():
    eng = refused_fleet()
    eng.iterate()
    (h2,) = [h for h in eng.tree.hypotheses.values() if not eng.tree.is_map(h.left)
             or not eng.tree.is_map(h.right)]
    # C's map now shows other walls where it overlaps A + B (the world upside
    # down): the loop's placement of C fails on the new data.
    other = crop("C", *STAGES[2]["C"], w=np.flipud(world()).copy())
    eng.update_map("C", other, 3)
    events = eng.iterate()
    assert any(e.kind == "delete" and e.hypothesis == h2.id for e in events)
    assert h2.id not in eng._support and eng.summary()["largest"] < 3
    assert any(e.kind == DELETED and e.hyp.id == h2.id for e in eng.rejected)
    assert not any(e.kind == "accept" and e.merger == "cycle" and e.right == "C"
                   for e in eng.iterate())
