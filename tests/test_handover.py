"""The heal of a partition in-process: two mergers' states merged by the one that stays."""

from __future__ import annotations

import msgpack
import pytest
from integration.conftest import write_fleet_maps
from remmerg.node.merge_service import MergeService
from remmerg.node.persist import MergerSnapshot, pack_snapshot

from remmerg.codec.wire import decode_tree, encode_map
from remmerg.global_merging.tree import DELETED


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    from remmerg.maps.mapio import read_map

    return [read_map(p) for p in write_fleet_maps(tmp_path_factory.mktemp("maps"), n=3)]


def _side(merger_id: str, maps, robots: list[int], tmp_path) -> MergeService:
    m = MergeService("f", merger_id, state=tmp_path / f"{merger_id}.state", t_max=0.5)
    m.activate()
    for i in robots:
        m.on_map(f"remmerg/f/map/r{i}", encode_map(f"r{i}", 1, maps[i], fleet="f", stamp=0.0))
    for k in range(6):
        m.step(float(k * 10))
        if m.engine.tree.hypotheses:
            break
    return m


def test_the_active_merger_adopts_both_sides(maps, tmp_path):
    a = _side("m-a", maps, [0, 1], tmp_path)
    b = _side("m-b", maps, [1, 2], tmp_path)
    # side B's evidence against something: a deleted entry only it has
    h = next(iter(b.engine.tree.hypotheses.values()))
    b.engine.tree.delete(h.id, b.engine.rejected, reason="contradicted on side B")
    b.version += 5
    b.persist()
    before = {s.merger_id: (s.epoch, s.version) for s in (a, b)}
    a.on_tree("remmerg/f/tree", b.latest or b.tree_message(b.engine.summary()))
    assert a.active and a.state_requests(0.0, 1.0) == []  # m-b's token not seen yet
    a.on_liveliness("remmerg/f/alive/merger/m-b", "put")
    assert a.state_requests(0.0, 1.0) == ["m-b"]
    a.on_map("remmerg/f/map/r2", encode_map("r2", 1, maps[2], fleet="f", stamp=0.0))
    tree = decode_tree(a.on_state("remmerg/f/state/m-b", b.store.snapshot))
    assert set(tree.map_versions) == {"r0", "r1", "r2"}
    assert tree.version > max(v for _, v in before.values())
    assert tree.epoch > max(e for e, _ in before.values())
    assert any(e["id"] == h.id and e["kind"] == DELETED for e in tree.rejected)
    assert a.absorbed == {"m-b": before["m-b"]} and a.handovers == 1
    assert a.store.snapshot is not None  # persisted before it went out
    assert a.state_requests(1e3, 1.0) == []  # taken: not asked again
    # the same hand-over again (a repeated request answered late) is nothing new
    epoch, version = a.epoch, a.version
    assert a.on_state("remmerg/f/state/m-b", b.store.snapshot) is None
    assert (a.epoch, a.version, a.handovers) == (epoch, version, 1)
    # a newer state of the same merger is merged again; the merge is idempotent on content
    b.version += 1
    b.persist()
    again = decode_tree(a.on_state("remmerg/f/state/m-b", b.store.snapshot))
    assert again.summary()["hypotheses"] == tree.summary()["hypotheses"]
    assert again.rejected == tree.rejected and again.version > tree.version
    a.step(1e6)  # the engine carries on from the merged state
    assert a.engine.tree.problems() == []


def test_a_state_request_is_repeated_until_a_hand_over_arrives(maps, tmp_path):
    a = _side("m-a", maps, [0, 1], tmp_path)
    b = _side("m-b", maps, [1, 2], tmp_path)
    b.active = False  # a stand-by: it publishes no tree that would ask again
    a.on_liveliness("remmerg/f/alive/merger/m-b", "put")
    asked = [t for t in range(0, 40) if a.state_requests(float(t), 1.0)]
    assert asked == [0, 1, 3, 7, 15, 23, 31, 39]  # backing off to 8 periods apart
    a.on_liveliness("remmerg/f/alive/merger/m-b", "put")  # seen again: asked at once
    assert a.state_requests(40.0, 1.0) == ["m-b"]
    assert a.on_state("remmerg/f/state/m-b", b.store.snapshot) is not None
    assert not any(a.state_requests(float(t), 1.0) for t in range(41, 100))
    a.on_liveliness("remmerg/f/alive/merger/m-b", "delete")
    a.on_liveliness("remmerg/f/alive/merger/m-b", "put")  # back: it may hold new evidence
    assert a.state_requests(100.0, 1.0) == ["m-b"]


def test_a_garbage_hand_over_is_counted_and_dropped(maps, tmp_path):
    a = _side("m-a", maps, [0, 1], tmp_path)
    state = a.engine.to_state()
    bad = [b"\xc1garbage", msgpack.packb({"schema": 1, "kind": "merger-state"}),
           pack_snapshot(MergerSnapshot("other-fleet", "m-b", 1, 1, b"", {})),
           pack_snapshot(MergerSnapshot("f", "m-b", 1, 1, msgpack.packb({"schema": 1}), {})),
           pack_snapshot(MergerSnapshot("f", "m-b", 1, 1, msgpack.packb(
               {**state, "tree": {"maps": ["r0"], "hypotheses": [{"id": 3}]}}), {}))]
    for payload in bad:
        assert a.on_state("remmerg/f/state/m-b", payload) is None
    assert a.malformed == len(bad) and a.engine.to_state() == state and a.active
