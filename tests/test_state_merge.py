"""Merging the engine states of two sides of a partition (remmerg.global_merging.state_merge).

States are drawn as a fleet that split: a common history of merges, then each
side takes a random part of the fleet's maps, merges some of its items (right
or wrong), deletes some of its merges (``deleted`` entries), rejects some
proposals and counts attempts, with map versions growing on each side.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.errors import WireFormatError
from remmerg.global_merging.engine import STATE_SCHEMA, Engine, EngineParams
from remmerg.global_merging.state_merge import (
    canonical,
    contested,
    evidence,
    history_by_origin,
    merge_states,
)
from remmerg.global_merging.tree import (
    DELETED,
    PROPOSAL,
    Hypothesis,
    HypothesisTree,
    MergeHistory,
    RejectedList,
)
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D

CELL = 0.1


class Side:
    """One merger's view of the fleet, changed like an engine would change it."""

    def __init__(self, origin: str, maps: dict[str, int]) -> None:
        self.origin = origin
        self.versions = dict(maps)
        self.tree = HypothesisTree()
        for m in sorted(maps):
            self.tree.add_map(m)
        self.rejected, self.history = RejectedList(), MergeHistory()
        self.iteration = 0
        self.history_by: dict = {}

    def copy(self, origin: str) -> Side:
        s = Side(origin, {})
        state = self.state()
        s.versions = dict(self.versions)
        s.tree = HypothesisTree.from_dict(state["tree"])
        s.rejected = RejectedList.from_list(state["rejected"])
        s.history = MergeHistory.from_list(state["history"])
        s.iteration = self.iteration
        # what the copy inherits is attributed to the merger that did it
        s.history_by = {o: [[x, y, n] for (x, y), n in c.items()]
                        for o, c in history_by_origin(state).items()}
        return s

    def add_maps(self, maps: dict[str, int]) -> None:
        for m, v in maps.items():
            self.tree.add_map(m)
            self.versions[m] = max(self.versions.get(m, -1), v)

    def step(self, rng: random.Random, truth: dict[str, Rigid2D]) -> None:
        self.iteration += 1
        top = self.tree.top_level()
        for m in rng.sample(sorted(self.versions), k=min(2, len(self.versions))):
            self.versions[m] += rng.randint(1, 3)
        if len(top) >= 2:
            x, y = rng.sample(top, 2)
            self.history.record(x, y, f"sig{rng.randint(0, 3)}")
            t = truth[self.tree.leftmost(x)].inverse() @ truth[self.tree.leftmost(y)]
            if rng.random() < 0.3:
                t = Rigid2D(t.x + rng.choice((-3.0, 3.0)), t.y, t.yaw)  # a wrong merge
            h = Hypothesis.make(x, y, t, rng.uniform(0.9, 1.0), 0.95, cell=CELL,
                                versions={m: self.versions[m] for m in self.tree.leaves(x)
                                          + self.tree.leaves(y)}, created=self.iteration)
            if h.id in self.rejected:
                return
            if rng.random() < 0.25:
                self.rejected.add(h, kind=PROPOSAL, iteration=self.iteration, reason="low")
            else:
                self.tree.add(h)
        hyps = list(self.tree.hypotheses)
        if hyps and rng.random() < 0.3:
            self.tree.delete(rng.choice(hyps), self.rejected, iteration=self.iteration,
                             reason="contradicted")
            self.history.prune(i for i in self.history_items() if i not in self.tree)

    def history_items(self) -> set[str]:
        return {x for row in self.history.to_list() for x in row[:2]}

    def state(self) -> dict:
        return {"schema": STATE_SCHEMA, "params": EngineParams().to_dict(),
                "iteration": self.iteration, "t_lok": None, "map_versions": dict(self.versions),
                "tree": self.tree.to_dict(), "rejected": self.rejected.to_list(),
                "history": self.history.to_list(), "pending": [], "judged": {},
                "alternatives": [], "support": {}, "log": [], "origin": self.origin,
                "history_by": self.history_by}


def split_fleet(seed: int, n: int = 8, common: int = 3, steps: int = 6) -> tuple[dict, dict]:
    """Two states of a fleet of ``n`` maps that split after ``common`` steps."""
    rng = random.Random(seed)
    names = [f"r{i}" for i in range(n)]
    truth = {m: Rigid2D(rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-math.pi, math.pi))
             for m in names}
    first = rng.sample(names, k=rng.randint(2, n))
    base = Side("m-a", {m: 1 for m in first})
    for _ in range(common):
        base.step(rng, truth)
    a, b = base.copy("m-a"), base.copy("m-b")
    rest = [m for m in names if m not in first]
    rng.shuffle(rest)
    cut = rng.randint(0, len(rest))
    a.add_maps({m: 1 for m in rest[:cut]})
    b.add_maps({m: 1 for m in rest[cut:]})
    for side in (a, b):
        for _ in range(rng.randint(0, steps)):
            side.step(rng, truth)
    return a.state(), b.state()


def _ids_free(state: dict) -> dict:
    """A state without its origin (the result's is one of the inputs')."""
    return {k: v for k, v in canonical(state).items() if k != "origin"}


def _deleted(state: dict) -> set[str]:
    return {e["id"] for e in state["rejected"] if e["kind"] == DELETED}


seeds = st.integers(0, 10**6)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_merge_is_commutative(seed):
    a, b = split_fleet(seed)
    assert merge_states(a, b) == merge_states(b, a)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_merging_a_state_with_itself_changes_nothing(seed):
    a, b = split_fleet(seed)
    for s in (a, b, merge_states(a, b)):
        assert _ids_free(merge_states(s, s)) == _ids_free(s)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_no_map_lost_no_version_backwards_no_deleted_entry_lost(seed):
    a, b = split_fleet(seed)
    m = merge_states(a, b)
    for s in (a, b):
        for robot, v in s["map_versions"].items():
            assert m["map_versions"][robot] >= v
    assert set(m["tree"]["maps"]) == set(a["tree"]["maps"]) | set(b["tree"]["maps"])
    assert _deleted(m) == _deleted(a) | _deleted(b)
    # nothing the evidence speaks against is in the tree
    assert not {h["id"] for h in m["tree"]["hypotheses"]} & _deleted(m)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_the_merged_state_is_a_sound_engine_state(seed):
    a, b = split_fleet(seed)
    m = merge_states(a, b)
    eng = Engine.from_state(m)
    assert eng.tree.problems() == []
    assert set(eng.tree.maps) == set(m["map_versions"])
    # every hypothesis of either side is in the tree, rejected, or lost a component
    items = set(eng.tree.maps) | set(eng.tree.hypotheses)
    for s in (a, b):
        for h in s["tree"]["hypotheses"]:
            placed = h["id"] in eng.tree.hypotheses or h["id"] in eng.rejected
            assert placed or h["left"] not in items or h["right"] not in items or any(
                g["id"] in eng.tree.hypotheses and {g["left"], g["right"]} == {h["left"], h["right"]}
                for g in m["tree"]["hypotheses"])


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_histories_add_up(seed):
    a, b = split_fleet(seed)
    m = merge_states(a, b)
    total = {tuple(r[:2]): r[2] for r in m["history"]}
    by_a, by_b = history_by_origin(a), history_by_origin(b)
    for pair, n in total.items():
        # the attempts of each origin, counted once each (shared ones once)
        want = sum(max(by_a.get(o, {}).get(pair, 0), by_b.get(o, {}).get(pair, 0))
                   for o in set(by_a) | set(by_b))
        assert n == want
    for s in (a, b):
        for x, y, n, _ in s["history"]:
            if x in Engine.from_state(m).tree and y in Engine.from_state(m).tree:
                assert total[(min(x, y), max(x, y))] >= n


@settings(max_examples=40, deadline=None)
@given(seeds, seeds)
def test_merging_is_associative_on_three_sides(seed1, seed2):
    a, b = split_fleet(seed1)
    _, c = split_fleet(seed2)
    left = merge_states(merge_states(a, b), c)
    right = merge_states(a, merge_states(b, c))
    assert set(left["map_versions"].items()) == set(right["map_versions"].items())
    assert _deleted(left) == _deleted(right)


def test_attempts_made_on_both_sides_during_the_partition_add_up():
    base = Side("m-a", {"r0": 1, "r1": 1})
    for _ in range(5):
        base.history.record("r0", "r1", "s")
    a, b = base.copy("m-a"), base.copy("m-b")
    for _ in range(3):
        a.history.record("r0", "r1", "s")
    for _ in range(2):
        b.history.record("r0", "r1", "s")
    m = merge_states(a.state(), b.state())
    assert m["history"] == [["r0", "r1", 10, "s"]]
    # merged again with one of the sides: the shared attempts are not counted twice
    assert merge_states(m, b.state())["history"] == [["r0", "r1", 10, "s"]]


def _pair_state(hyps: list[Hypothesis], rejected: list[tuple[Hypothesis, str]] = (),
                versions: dict | None = None, origin: str = "m") -> dict:
    s = Side(origin, versions or {"r0": 1, "r1": 1, "r2": 1})
    for h in hyps:
        s.tree.add(h)
    for h, kind in rejected:
        s.rejected.add(h, kind=kind)
    return s.state()


def test_a_conflict_is_settled_by_the_evidence_not_the_side():
    right = Hypothesis.make("r0", "r1", Rigid2D(1.0, 0.0, 0.0), 0.96, 0.95, cell=CELL)
    wrong = Hypothesis.make("r0", "r1", Rigid2D(4.0, 0.0, 0.0), 0.97, 0.95, cell=CELL)
    a, b = _pair_state([right], origin="m-a"), _pair_state([wrong], origin="m-b")
    assert contested(a, b) == sorted([right.id, wrong.id])
    # recorded scores alone: the wrong one scored higher on its side
    assert [h["id"] for h in merge_states(a, b)["tree"]["hypotheses"]] == [wrong.id]
    # on the newest maps the right one holds: it wins, from either side
    ev = {right.id: 0.97, wrong.id: 0.80}
    for x, y in ((a, b), (b, a)):
        m = merge_states(x, y, evidence=ev)
        assert [h["id"] for h in m["tree"]["hypotheses"]] == [right.id]
        lost = {e["id"]: e for e in m["rejected"]}[wrong.id]
        assert lost["kind"] == PROPOSAL and "lost to" in lost["reason"]


def test_a_hypothesis_deleted_on_one_side_does_not_come_back_from_the_other():
    h = Hypothesis.make("r0", "r1", Rigid2D(1.0, 0.0, 0.0), 0.96, 0.95, cell=CELL)
    up = Hypothesis.make(h.id, "r2", Rigid2D(0.0, 2.0, 0.0), 0.96, 0.95, cell=CELL)
    a = _pair_state([h, up], origin="m-a")
    b = _pair_state([], [(h, DELETED)], origin="m-b")
    m = merge_states(a, b)
    assert m["tree"]["hypotheses"] == []  # h is contradicted, `up` stood on it
    assert _deleted(m) == {h.id}
    # a proposal entry of the other side does not remove an accepted hypothesis
    c = _pair_state([], [(h, PROPOSAL)], origin="m-c")
    m2 = merge_states(_pair_state([h], origin="m-a"), c)
    assert [x["id"] for x in m2["tree"]["hypotheses"]] == [h.id]
    assert m2["rejected"] == []


def test_the_same_placement_in_the_other_orientation_is_one_merge():
    h = Hypothesis.make("r0", "r1", Rigid2D(1.0, 0.5, 0.3), 0.96, 0.95, cell=CELL)
    g = Hypothesis.make("r1", "r0", Rigid2D(1.0, 0.5, 0.3).inverse(), 0.96, 0.95, cell=CELL)
    m = merge_states(_pair_state([h]), _pair_state([g]))
    assert len(m["tree"]["hypotheses"]) == 1 and m["rejected"] == []


def test_alternatives_and_support_are_carried():
    h1 = Hypothesis.make("r0", "r1", Rigid2D(1.0, 0.0, 0.0), 0.96, 0.95, cell=CELL)
    h2 = Hypothesis.make(h1.id, "r2", Rigid2D(0.0, 2.0, 0.0), 0.96, 0.95, cell=CELL)
    a = _pair_state([h1, h2])
    a["support"] = {h1.id: h2.id, h2.id: h1.id}
    b = _pair_state([])
    b["alternatives"] = [{"left": "r0", "right": "r2", "iteration": 3, "reason": "ambiguous",
                          "placements": [[0.0, 1.0, 0.0, 0.96], [5.0, 1.0, 0.0, 0.955]]}]
    m = merge_states(a, b)
    assert m["support"] == a["support"] and m["alternatives"] == b["alternatives"]
    eng = Engine.from_state(m)
    assert eng.to_state()["support"] == a["support"]
    # support of a hypothesis that did not survive is dropped
    c = _pair_state([], [(h1, DELETED)])
    assert merge_states(a, c)["support"] == {}


def test_garbage_is_a_wire_format_error():
    a, _ = split_fleet(1)
    for bad in ({}, {"tree": 3}, {**a, "tree": {"maps": ["r0"], "hypotheses": [{"id": "h-x"}]}}):
        with pytest.raises(WireFormatError):
            merge_states(a, bad)


def test_evidence_scores_hypotheses_on_the_newest_maps():
    rng = np.random.default_rng(0)
    world = np.full((60, 60), 0, np.int8)
    world[rng.random(world.shape) < 0.08] = 100
    world[0, :] = world[-1, :] = world[:, 0] = world[:, -1] = 100
    g0 = OccupancyGrid.from_states(world[:, :40].copy(), CELL)
    g1 = OccupancyGrid.from_states(world[:, 20:].copy(), CELL)
    good = Hypothesis.make("r0", "r1", Rigid2D(2.0, 0.0, 0.0), 0.5, 0.95, cell=CELL)
    bad = Hypothesis.make("r0", "r1", Rigid2D(0.7, 1.3, 0.0), 0.99, 0.95, cell=CELL)
    ev = {**evidence(_pair_state([good], versions={"r0": 1, "r1": 1}), {"r0": g0, "r1": g1}),
          **evidence(_pair_state([bad], versions={"r0": 1, "r1": 1}), {"r0": g0, "r1": g1})}
    assert ev[good.id] > 0.95 > ev[bad.id]
    assert evidence(_pair_state([good], versions={"r0": 1, "r1": 1}), {"r0": g0}) == {}


def test_the_pair_a_hypothesis_was_accepted_through_is_carried():
    h1 = Hypothesis.make("r0", "r1", Rigid2D(1.0, 0.0, 0.0), 0.96, 0.95, cell=CELL)
    h2 = Hypothesis.make(h1.id, "r2", Rigid2D(0.0, 2.0, 0.0), 0.90, 0.85, cell=CELL)
    a, b = _pair_state([h1, h2]), _pair_state([h1, h2])
    a["through"] = {h2.id: ["r1", "r2"]}
    m = merge_states(a, b)
    assert m["through"] == {h2.id: ["r1", "r2"]}
    assert Engine.from_state(m)._through == {h2.id: ("r1", "r2")}
    # Two sides that say different pairs keep neither; a hypothesis gone keeps none.
    b["through"] = {h2.id: ["r0", "r2"]}
    assert merge_states(a, b)["through"] == {}
    assert merge_states(a, _pair_state([], [(h1, DELETED)]))["through"] == {}
