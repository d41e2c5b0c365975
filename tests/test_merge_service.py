"""The merger node inside an iteration, in-process: maps arriving meanwhile, the should_stop hook."""

from __future__ import annotations

import pytest
from integration.conftest import write_fleet_maps
from remmerg.node.merge_service import MergeService
from remmerg.node.persist import RESERVE, MergerStateFile, load_merger_state

from remmerg.codec.wire import decode_tree, encode_map, encode_tree
from remmerg.errors import WireFormatError
from remmerg.global_merging.engine import Engine, EngineParams


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    return write_fleet_maps(tmp_path_factory.mktemp("maps"), n=3)


def _map(path, robot: str, version: int) -> bytes:
    from remmerg.maps.mapio import read_map

    return encode_map(robot, version, read_map(path), fleet="f", stamp=0.0)


class _Inbox:
    """What the run loop's poll does: hand queued messages to the node, one batch per call."""

    def __init__(self, node: MergeService) -> None:
        self.node, self.batches, self.calls = node, [], 0

    def __call__(self) -> None:
        self.calls += 1
        if self.calls in dict(self.batches):
            for key, payload in dict(self.batches)[self.calls]:
                (self.node.on_tree if key.endswith("/tree") else self.node.on_map)(key, payload)


class _OldEngine(Engine):
    """An engine whose ``iterate`` predates the ``should_stop`` hook."""

    def iterate(self, t_max=None, *, progress=None):
        return super().iterate(t_max, progress=progress)


def _proposals(events) -> int:
    return sum(e.kind == "propose" for e in events)


def _node(maps, engine: Engine | None = None, **kw) -> MergeService:
    m = MergeService("f", "m1", **kw)
    if engine is not None:
        m.engine = engine
    m.activate()
    for i, p in enumerate(maps[:2]):
        m.on_map(f"remmerg/f/map/r{i}", _map(p, f"r{i}", 1))
    return m


def test_a_map_arriving_during_an_iteration_is_served_at_once_and_merged_next(maps):
    m = _node(maps)
    inbox = m.poll = _Inbox(m)
    inbox.batches = [(1, [("remmerg/f/map/r2", _map(maps[2], "r2", 1))])]
    m.step(0.0)
    assert inbox.calls >= 1  # polled from the progress callback, inside the iteration
    assert "r2" in m.raw_maps and m.maps["r2"].version == 1  # map queries get it now
    assert "r2" in m.engine.map_versions() and m.fresh_maps  # fed when the iteration ended
    tree = decode_tree(m.step(0.0))  # the next iteration starts with it (no idle wait)
    assert tree.map_versions == {"r0": 1, "r1": 1, "r2": 1}


def test_without_the_hook_the_engine_gets_no_should_stop(maps):
    m = _node(maps, _OldEngine(EngineParams()))
    inbox = m.poll = _Inbox(m)
    assert set(m._hooks()) == {"progress"}
    inbox.batches = [(1, [("remmerg/f/map/r2", _map(maps[2], "r2", 1))])]
    m.step(0.0)  # the map waits for the end of the iteration, then is fed
    assert m.stopped_early == 0 and m.engine.map_versions().get("r2") == 1
    m.poll = None
    assert m._hooks() == {}  # no publisher, no poll: a bare iteration as before


def test_with_the_hook_a_pending_map_ends_the_iteration_after_map_wait(maps):
    m = _node(maps, map_wait=3600.0)
    inbox = m.poll = _Inbox(m)
    assert set(m._hooks()) == {"progress", "should_stop"}
    inbox.batches = [(1, [("remmerg/f/map/r2", _map(maps[2], "r2", 1))])]
    m.step(0.0)  # the map may wait an hour: the iteration makes its attempts
    assert m.stopped_early == 0 and _proposals(m.engine.log) >= 1
    assert m.engine.map_versions().get("r2") == 1
    m.map_wait = 0.0
    before = len(m.engine.log)
    inbox.calls, inbox.batches = 0, [(1, [("remmerg/f/map/r2", _map(maps[2], "r2", 2))])]
    m.step(1.0)  # right after re-evaluation a new version is pending: no attempt this time
    assert m.stopped_early == 1 and _proposals(list(m.engine.log)[before:]) == 0
    assert m.engine.map_versions()["r2"] == 2 and m.fresh_maps
    m.step(2.0)  # the next iteration starts with it and makes the attempts
    assert _proposals(list(m.engine.log)[before:]) >= 1 and m.stopped_early == 1


def _tree(merger_id: str, version: int) -> bytes:
    return encode_tree(fleet="f", merger_id=merger_id, epoch=1, version=version, stamp=0.0,
                       summary={"hypotheses": [], "roots": [], "rejected": [], "maps": {}, "largest": 0},
                       map_versions={})


def test_stepping_down_during_an_iteration_publishes_and_persists_nothing(maps, tmp_path):
    state = tmp_path / "m.state"
    m = _node(maps, state=state)
    inbox = m.poll = _Inbox(m)
    inbox.batches = [(1, [("remmerg/f/tree", _tree("m0", 7))])]  # a smaller id is active
    before = load_merger_state(state)
    assert m.step(0.0) is None and not m.active and _proposals(m.engine.log) == 0
    assert load_merger_state(state) == before and m.max_seen == 7


def test_state_file_reserves_versions_in_blocks_and_checks_the_fleet(tmp_path):
    path = tmp_path / "s.state"
    store = MergerStateFile(path, "f", "m1")
    store.reserve(1, 5)
    assert not path.exists()  # no good state yet: nothing to reserve against
    store.save(b"engine-1", 1, 3)
    assert load_merger_state(path).version == 3 and store.reserved == 3
    store.reserve(1, 4)
    assert load_merger_state(path).version == 4 + RESERVE
    mtime = path.stat().st_mtime_ns
    for v in range(5, 4 + RESERVE + 1):
        store.reserve(1, v)  # covered by the block: no write
    assert path.stat().st_mtime_ns == mtime
    store.reserve(1, 5 + RESERVE)
    snap = load_merger_state(path)
    assert snap.version == 5 + 2 * RESERVE and snap.engine == b"engine-1"
    assert MergerStateFile(path, "f", "m1").load().engine == b"engine-1"
    with pytest.raises(WireFormatError, match="fleet"):
        MergerStateFile(path, "other", "m1").load()
    memory = MergerStateFile(None, "f", "m1")
    memory.save(b"x", 1, 1)
    assert memory.good == b"x" and memory.load() is None


def test_the_status_reports_the_map_cells_held(maps):
    standby = MergeService("f", "m2")  # not active: it keeps the maps, its engine has none
    for i, p in enumerate(maps):
        standby.on_map(f"remmerg/f/map/r{i}", _map(p, f"r{i}", 1))
    cells = sum(msg.grid.logodds.nbytes for msg in standby.maps.values()) / 2**20
    held = standby.status()["held_mib"]
    assert held["maps"] == 0 and held["renders"] == 0
    assert held["newer_maps"] == pytest.approx(cells, abs=0.01) and cells > 0.1
    assert held["payloads"] == pytest.approx(
        sum(map(len, standby.raw_maps.values())) / 2**20, abs=0.01)
    m = _node(maps)
    m.on_map("remmerg/f/map/r2", _map(maps[2], "r2", 1))
    m.step(0.0)
    held = m.status()["held_mib"]
    assert held["maps"] == pytest.approx(cells, abs=0.01) and held["newer_maps"] == 0
    renders = sum(g.logodds.nbytes for _, g in m.engine._renders.values()) / 2**20
    assert held["renders"] == pytest.approx(renders, abs=0.01)
