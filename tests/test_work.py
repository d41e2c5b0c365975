"""Remote local merges without Zenoh: the codec, the worker's logic, the engine's plan."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from remmerg.codec.work import (
    decode_reply,
    decode_request,
    encode_missing,
    encode_reply,
    encode_request,
    work_key,
)
from remmerg.errors import WireFormatError
from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.global_merging.proposer import ProposalRequest, Proposer, content_hash
from remmerg.local_merging.local_merger import MergeOptions, get_merger
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.world import generate_rooms


@pytest.fixture(scope="module")
def pair() -> tuple[OccupancyGrid, OccupancyGrid]:
    s = generate_rooms(7, rows=2, cols=3, resolution=0.1, boxes=4).states()
    w = s.shape[1]
    a = OccupancyGrid.from_states(s[:, : int(0.7 * w)].copy(), 0.1)
    b = OccupancyGrid.from_states(np.rot90(s[:, int(0.3 * w):], 1).copy(), 0.1,
                                  Rigid2D(2.0, -1.0, 0.3))
    return a, b


def test_request_round_trips_with_maps_and_hashes(pair):
    a, b = pair
    req = ProposalRequest.make("hough", a, b, [Rigid2D(1.0, 2.0, 0.5)], MergeOptions(hset=8))
    got = decode_request(encode_request(req, "r-1", inline_a=True, inline_b=False))
    assert got.id == "r-1" and got.merger == "hough" and got.options == req.options
    assert got.rejected == req.rejected and got.b is None
    assert got.a_hash == content_hash(a) and content_hash(got.a) == got.a_hash
    assert np.array_equal(got.a.logodds, a.logodds)


def test_request_with_a_map_that_is_not_its_hash_is_refused(pair):
    a, b = pair
    req = ProposalRequest.make("hough", a, b, [], MergeOptions())
    forged = ProposalRequest(a, b, (), req.options, "hough", content_hash(b), req.b_hash)
    with pytest.raises(WireFormatError, match="hash"):
        decode_request(encode_request(forged, "x", inline_a=True, inline_b=True))


@pytest.mark.parametrize("payload", [b"", b"\x93junk", msgpack.packb({"schema": 1}),
                                     msgpack.packb({"schema": 1, "kind": "merge_reply", "id": "a",
                                                    "a": "0" * 40, "b": "0" * 40,
                                                    "candidates": [[0, 0, 0, 2.0, 0, 0, 1, ""]],
                                                    "skipped": []}),
                                     msgpack.packb([1, 2, 3])])
def test_garbage_replies_raise(payload):
    with pytest.raises(WireFormatError):
        decode_reply(payload)


def test_worker_logic_computes_what_the_merger_would(pair):
    from remmerg.node.worker import MergeWorker

    a, b = pair
    opts = MergeOptions()
    req = ProposalRequest.make("hough", a, b, [], opts)
    w = MergeWorker()
    assert decode_reply(w.handle(encode_request(req, "1", inline_a=False, inline_b=False))
                        ).missing == (req.a_hash, req.b_hash)
    rep = decode_reply(w.handle(encode_request(req, "2", inline_a=True, inline_b=True)))
    again = decode_reply(w.handle(encode_request(req, "3", inline_a=False, inline_b=False)))
    here = get_merger("hough").propose(a, b, [], opts)
    assert rep.result.candidates == here.candidates == again.result.candidates
    assert rep.id == "2" and again.id == "3" and w.hits == 2
    with pytest.raises(WireFormatError):
        w.handle(b"garbage")
    assert w.malformed == 1


def test_reply_and_missing_round_trip(pair):
    a, b = pair
    res = get_merger("hough").propose(a, b, [], MergeOptions())
    rep = decode_reply(encode_reply("i", "a" * 40, "b" * 40, res, 0.5))
    assert rep.result.candidates == res.candidates and rep.seconds == 0.5
    assert decode_reply(encode_missing("i", ["c" * 40])).missing == ("c" * 40,)
    assert work_key("f", "w1") == "remmerg/f/work/w1/merge"


class _Recorder(Proposer):
    """Records the plans and the attempts actually made."""

    def __init__(self) -> None:
        self.log: list[tuple[str, object]] = []

    def capacity(self) -> int:
        return 1

    def prefetch(self, requests):
        self.log.append(("plan", [r.key() for r in requests]))

    def propose(self, merger, a, b, rejected, options):
        self.log.append(("made", ProposalRequest.make(merger.name, a, b, rejected, options).key()))
        return merger.propose(a, b, rejected, options)


def test_the_plan_is_the_attempts_the_engine_then_makes(pair):
    """Every attempt is the next request of the latest plan (plans are made before
    the attempts and again after each accept): same pair, maps, rejections, options."""
    a, b = pair
    eng = Engine(EngineParams())
    rec = _Recorder()
    eng.proposer = rec
    s = a.states().copy()
    grids = {"m0": a, "m1": b, "m2": OccupancyGrid.from_states(s[:, ::-1].copy(), 0.1),
             "m3": OccupancyGrid.from_states(np.rot90(s, 2).copy(), 0.1)}
    for k, g in grids.items():
        eng.update_map(k, g, 1)
    for _ in range(3):
        eng.iterate(None)
    plan: list = []
    made = hits = 0
    for kind, what in rec.log:
        if kind == "plan":
            plan = list(what)
        else:
            made += 1
            hits += bool(plan)
            assert plan and what == plan.pop(0)  # the attempt is the plan's next one
    assert made >= 3 and hits == made


def test_an_iteration_told_to_stop_plans_nothing_for_the_workers(pair):
    """A caller that wants the iteration over (new maps waiting) gets no attempt, so no
    plan either: the requests would be stale before the next iteration."""
    a, b = pair
    eng = Engine(EngineParams())
    rec = _Recorder()
    eng.proposer = rec
    for k, g in {"m0": a, "m1": b}.items():
        eng.update_map(k, g, 1)
    eng.iterate(None, should_stop=lambda: True)
    assert rec.log == []
    eng.iterate(None)
    assert rec.log and rec.log[0][0] == "plan"


def test_the_re_checks_due_are_planned_for_the_workers_and_change_nothing():
    """A hypothesis whose maps grew is judged again (a fresh proposal and a second
    opinion): with workers, those local merges are planned before the
    re-evaluation, exactly as they are then asked for, and the tree is the one an
    engine without workers builds."""
    s = generate_rooms(7, rows=2, cols=3, resolution=0.1, boxes=4).states()
    w = s.shape[1]

    def maps(part: float) -> dict[str, OccupancyGrid]:
        return {"m0": OccupancyGrid.from_states(s[:, : int(part * w)].copy(), 0.1),
                "m1": OccupancyGrid.from_states(np.rot90(s[:, int(0.3 * w):], 1).copy(), 0.1,
                                                Rigid2D(2.0, -1.0, 0.3))}

    engines = []
    for rec in (_Recorder(), None):
        eng = Engine(EngineParams(merger="auto", rival_mergers=("hough",)))
        if rec is not None:
            eng.proposer = rec
        for version, part in enumerate((0.6, 0.8, 1.0)):
            for k, g in maps(part).items():
                eng.update_map(k, g, version)
            eng.iterate(None)
        engines.append((eng, rec))
    (eng, rec), (alone, _) = engines
    assert rec is not None
    assert [(e.kind, e.hypothesis, e.score) for e in eng.log] == \
        [(e.kind, e.hypothesis, e.score) for e in alone.log]
    plans = [what for kind, what in rec.log if kind == "plan"]
    made = [what for kind, what in rec.log if kind == "made"]
    attempts = sum(1 for e in eng.log if e.kind == "propose")
    # Two re-checks (at 0.8 and at 1.0 of the room), each a fresh proposal and a
    # Hough second opinion (the hypothesis came from auto's feature matcher), both
    # planned in that order and then asked for in that order.
    rechecks = [p for p in plans if len(p) == 2]
    assert len(rechecks) == 2 and len(made) == attempts + 4
    for plan in rechecks:
        i = made.index(plan[0])
        assert made[i:i + 2] == plan
    assert {h.merger for h in eng.tree.hypotheses.values()} == {"features"}


def test_the_attempts_through_pairs_of_maps_are_planned_and_change_nothing():
    """In a deadlock the engine tries pairs of maps across its items (parts.py): with
    workers those attempts are the plan's next requests, and the log is the one an
    engine without workers writes."""
    from tests.test_engine import SmallOnlyMerger, deadlocked

    engines = []
    for rec in (_Recorder(), None):
        eng = Engine(EngineParams(merger="small", min_overlap=700, min_constraint=0.0),
                     SmallOnlyMerger())
        if rec is not None:
            eng.proposer = rec
        deadlocked(eng)
        for _ in range(4):
            eng.iterate(None)
        engines.append((eng, rec))
    (eng, rec), (alone, _) = engines
    assert rec is not None
    assert [(e.kind, e.hypothesis, e.score, e.reason) for e in eng.log] == \
        [(e.kind, e.hypothesis, e.score, e.reason) for e in alone.log]
    assert any(e.kind == "accept" and "through" in e.reason for e in eng.log)
    plan: list = []
    made = 0
    for kind, what in rec.log:
        if kind == "plan":
            plan = list(what)
        else:
            made += 1
            assert plan and what == plan.pop(0)  # the attempt is the plan's next one
    assert made == sum(1 for e in eng.log if e.kind == "propose") >= 3
