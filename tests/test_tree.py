"""Hypothesis tree, rejected list and merge history (thesis 3.2.1-3.2.2)."""

from __future__ import annotations

import math

import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from remmerg.global_merging.tree import (
    DELETED,
    PROPOSAL,
    Hypothesis,
    HypothesisTree,
    MergeHistory,
    RejectedList,
    hypothesis_id,
)
from remmerg.maps.transform import Rigid2D

CELL = 0.05


def hyp(left: str, right: str, x: float = 1.0, y: float = 0.0, yaw: float = 0.0,
        score: float = 0.97) -> Hypothesis:
    return Hypothesis.make(left, right, Rigid2D(x, y, yaw), score, 0.95, cell=CELL)


def tree_of(*maps: str) -> HypothesisTree:
    t = HypothesisTree()
    for m in maps:
        t.add_map(m)
    return t


def four_map_tree() -> tuple[HypothesisTree, Hypothesis, Hypothesis, Hypothesis]:
    """H3 = <H1, H2>, H1 = <M1, M2>, H2 = <M3, M4> (thesis figure 3.6)."""
    t = tree_of("M1", "M2", "M3", "M4")
    h1, h2 = hyp("M1", "M2", 1.0), hyp("M3", "M4", 2.0)
    t.add(h1)
    t.add(h2)
    h3 = hyp(h1.id, h2.id, 3.0)
    t.add(h3)
    return t, h1, h2, h3


def test_ids_are_deterministic_and_quantised():
    a = hypothesis_id("M1", "M2", Rigid2D(1.0, 2.0, 0.3), CELL)
    assert a == hypothesis_id("M1", "M2", Rigid2D(1.001, 2.001, 0.3 + math.radians(0.1)), CELL)
    assert a != hypothesis_id("M1", "M2", Rigid2D(1.2, 2.0, 0.3), CELL)
    assert a != hypothesis_id("M2", "M1", Rigid2D(1.0, 2.0, 0.3), CELL)
    assert a.startswith("h-")


def test_poses_compose_down_the_tree():
    t, h1, h2, h3 = four_map_tree()
    poses = t.map_poses(h3.id)
    assert poses["M1"] == Rigid2D.identity()
    assert poses["M2"].close_to(h1.transform, dist=1e-12, angle=1e-12)
    assert poses["M3"].close_to(h3.transform, dist=1e-12, angle=1e-12)
    assert poses["M4"].close_to(h3.transform @ h2.transform, dist=1e-12, angle=1e-12)
    assert t.leaves(h3.id) == ["M1", "M2", "M3", "M4"]
    assert t.leftmost(h3.id) == "M1"
    assert t.bottom_up() == [h1.id, h2.id, h3.id]


def test_add_refuses_items_that_are_not_top_level():
    t, _, _, h3 = four_map_tree()
    with pytest.raises(ValueError, match="already part of"):
        t.add(hyp("M1", "M3"))
    with pytest.raises(ValueError, match="unknown item"):
        t.add(hyp(h3.id, "M9"))
    with pytest.raises(ValueError, match="invalid map id"):
        t.add_map("h-123")


def test_scenario_1_top_level_hypothesis_goes_to_the_rejected_list():
    t, h1, h2, h3 = four_map_tree()
    rej = RejectedList()
    out = t.delete(h3.id, rej, reason="test")
    assert [h.id for h in out.deleted] == [h3.id]
    assert out.rejected is not None and out.rejected.hyp.id == h3.id
    assert out.rejected.kind == DELETED
    assert [e.hyp.id for e in rej] == [h3.id]
    assert sorted(t.top_level()) == sorted([h1.id, h2.id])
    assert t.problems() == []


def test_scenario_2_dependants_are_deleted_only_the_lowest_is_rejected():
    t, h1, h2, h3 = four_map_tree()
    rej = RejectedList()
    out = t.delete(h1.id, rej)
    assert [h.id for h in out.deleted] == [h1.id, h3.id]
    assert [e.hyp.id for e in rej] == [h1.id]
    assert h3.id not in t and h1.id not in t
    # H2 survives, M1 and M2 are top-level again; every map is still a leaf once.
    assert sorted(t.top_level()) == sorted(["M1", "M2", h2.id])
    assert t.problems() == []


def test_scenario_3_rejected_dependants_are_dropped():
    t, h1, h2, h3 = four_map_tree()
    t.delete(h3.id)  # back to two top-level hypotheses, no rejection recorded
    rej = RejectedList()
    dependant = hyp(h1.id, h2.id, 5.0, score=0.5)
    rej.add(dependant, kind=PROPOSAL)
    unrelated = hyp("M3", "M4", 9.0, score=0.4)
    rej.add(unrelated, kind=PROPOSAL)
    out = t.delete(h1.id, rej)
    assert [e.hyp.id for e in out.dropped] == [dependant.id]
    assert sorted(e.hyp.id for e in rej) == sorted([unrelated.id, h1.id])
    # Every rejected entry refers to items that exist.
    assert all(e.hyp.left in t and e.hyp.right in t for e in rej)


def test_rejected_list_orients_transforms_and_never_downgrades():
    rej = RejectedList()
    h = hyp("M1", "M2", 1.0, 2.0, 0.5)
    rej.add(h, kind=DELETED)
    assert rej.transforms_for("M1", "M2")[0] == h.transform
    back = rej.transforms_for("M2", "M1")[0]
    assert (h.transform @ back).close_to(Rigid2D.identity(), dist=1e-9, angle=1e-9)
    rej.add(h, kind=PROPOSAL)
    assert rej.get(h.id).kind == DELETED
    assert rej.blocks("M2", "M1", back, dist=0.01, angle=0.01) is not None
    assert rej.blocks("M1", "M2", Rigid2D(3.0, 2.0, 0.5), dist=0.01, angle=0.01) is None


def test_history_counts_unordered_pairs_and_signatures():
    hist = MergeHistory()
    assert hist.count("a", "b") == 0
    hist.record("b", "a", "s1")
    assert hist.count("a", "b") == 1 and hist.unchanged("a", "b", "s1")
    assert not hist.unchanged("a", "b", "s2")
    hist.prune(["a"])
    assert hist.count("a", "b") == 0
    again = MergeHistory.from_list([["a", "b", 3, "x"]])
    assert again.count("b", "a") == 3 and again.to_list() == [["a", "b", 3, "x"]]


def test_tree_round_trips_through_a_dict():
    t, *_ = four_map_tree()
    back = HypothesisTree.from_dict(t.to_dict())
    assert back.to_dict() == t.to_dict()
    assert back.top_level() == t.top_level()


class TreeMachine(RuleBasedStateMachine):
    """Random add / merge / reject / delete sequences keep every invariant."""

    def __init__(self) -> None:
        super().__init__()
        self.tree = HypothesisTree()
        self.rejected = RejectedList()
        self.created: dict[str, tuple[str, str, Rigid2D]] = {}
        self.n = 0

    @rule()
    def add_map(self) -> None:
        self.n += 1
        assert self.tree.add_map(f"m{self.n}")

    @precondition(lambda self: len(self.tree.top_level()) >= 2)
    @rule(data=st.data(), x=st.integers(-50, 50), yaw=st.integers(-180, 179))
    def merge(self, data: st.DataObject, x: int, yaw: int) -> None:
        top = self.tree.top_level()
        a = data.draw(st.sampled_from(top))
        b = data.draw(st.sampled_from([t for t in top if t != a]))
        h = hyp(a, b, x * CELL, 0.0, math.radians(yaw))
        if h.id in self.tree or h.id in self.rejected:
            return
        self.tree.add(h)
        self.created[h.id] = (a, b, h.transform)

    @precondition(lambda self: len(self.tree.top_level()) >= 2)
    @rule(data=st.data(), x=st.integers(-50, 50))
    def reject(self, data: st.DataObject, x: int) -> None:
        top = self.tree.top_level()
        a, b = data.draw(st.sampled_from(top)), data.draw(st.sampled_from(top))
        if a != b:
            self.rejected.add(hyp(a, b, x * CELL, 7.0), kind=PROPOSAL)

    @precondition(lambda self: len(self.tree) > 0)
    @rule(data=st.data())
    def delete(self, data: st.DataObject) -> None:
        hid = data.draw(st.sampled_from(sorted(self.tree.hypotheses)))
        expected = {hid, *self.tree.ancestors(hid)}
        out = self.tree.delete(hid, self.rejected)
        assert {h.id for h in out.deleted} == expected
        assert out.rejected is not None and out.rejected.hyp.id == hid

    @invariant()
    def sound(self) -> None:
        assert self.tree.problems() == []
        leaves = [m for r in self.tree.top_level() for m in self.tree.leaves(r)]
        assert sorted(leaves) == sorted(self.tree.maps)
        for hid, h in self.tree.hypotheses.items():
            assert self.created[hid] == (h.left, h.right, h.transform)
            assert hypothesis_id(h.left, h.right, h.transform, CELL) == hid
        for e in self.rejected:
            assert e.hyp.left in self.tree and e.hyp.right in self.tree


TestTreeMachine = TreeMachine.TestCase
TestTreeMachine.settings = settings(max_examples=60, stateful_step_count=30, deadline=None)
