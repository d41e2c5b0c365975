"""Node logic in-process, without Zenoh: persistence, robot node, merger node."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from integration.conftest import write_fleet_maps
from remmerg.node.merge_service import MergeService
from remmerg.node.persist import (
    MergerSnapshot,
    VersionCounter,
    atomic_write,
    load_merger_state,
    save_merger_state,
)
from remmerg.node.robot import RobotNode
from remmerg.node.sources import ReplaySource, replay_stages

from remmerg.codec.wire import decode_tree, encode_map, encode_tree
from remmerg.errors import WireFormatError
from remmerg.local_merging.local_merger import LocalMerger, register_merger


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    return write_fleet_maps(tmp_path_factory.mktemp("maps"), n=3)


def test_atomic_write_replaces_whole_files_and_leaves_no_temp(tmp_path):
    f = tmp_path / "sub" / "x.bin"
    atomic_write(f, b"one")
    atomic_write(f, b"two")
    assert f.read_bytes() == b"two"
    assert [p.name for p in f.parent.iterdir()] == ["x.bin"]


def test_merger_snapshot_round_trip_and_bad_files(tmp_path):
    f = tmp_path / "m.state"
    assert load_merger_state(f) is None
    save_merger_state(f, MergerSnapshot("f", "m", 3, 17, b"engine", {"k": 1}))
    snap = load_merger_state(f)
    assert (snap.fleet, snap.merger_id, snap.epoch, snap.version, snap.engine) == ("f", "m", 3, 17, b"engine")
    f.write_bytes(b"\x00garbage")
    with pytest.raises(WireFormatError, match="m.state"):
        load_merger_state(f)
    f.write_bytes(msgpack.packb({"schema": 1, "kind": "merger-state"}))
    with pytest.raises(WireFormatError, match="schema"):
        load_merger_state(f)


def test_version_counter_survives_restarts(tmp_path):
    f = tmp_path / "r.version"
    c = VersionCounter(f)
    assert [c.next(), c.next()] == [0, 1]
    assert VersionCounter(f).next() == 2
    clock = iter([5.0, 5.0, 4.0])  # a clock that stalls and even goes back
    t = VersionCounter(clock=lambda: next(clock))
    assert [t.next(), t.next(), t.next()] == [5000, 5001, 5002]
    f.write_text("not a number")
    with pytest.raises(WireFormatError):
        VersionCounter(f)


def test_replay_source_steps_through_stages(maps, tmp_path):
    d = tmp_path / "stages"
    d.mkdir()
    for name in ("stage_01.yaml", "stage_00.yaml", "stage_00.pgm"):
        (d / name).write_text("")
    assert [p.name for p in replay_stages([d])] == ["stage_00.yaml", "stage_01.yaml"]
    src = ReplaySource([maps[0], maps[1]], interval=1.0)
    assert src.grid is None and src.advance(0.0) and src.grid is not None and not src.finished
    assert not src.advance(0.5)
    assert src.advance(0.6) and src.finished
    assert not src.advance(10.0)


def _fleet_dir(tmp_path, maps, robots=("rb", "ra", "rc")):
    """A fleet directory: each robot's stages are the maps from its index on."""
    import shutil

    for i, r in enumerate(robots):
        d = tmp_path / "fleet" / r
        d.mkdir(parents=True)
        for k, m in enumerate(maps[i:] or maps[-1:]):
            for suffix in (".yaml", ".pgm"):
                shutil.copy(m.with_suffix(suffix), d / f"stage_{k:02d}{suffix}")
    (tmp_path / "fleet" / "final").mkdir()  # the dataset layout's final maps: not a robot
    return tmp_path / "fleet"


def test_lazy_replay_reads_each_stage_when_due_and_shifts_by_its_phase(maps, tmp_path):
    from remmerg.maps.mapio import read_map

    src = ReplaySource(list(maps), interval=1.0, lazy=True, phase=0.25)
    assert src.grid is None and src.advance(0.1)  # stage 0 at once, whatever the phase
    assert src.grid.shape == read_map(maps[0]).shape
    assert not src.advance(0.6)  # 0.7 s: stage 1 is due at 0.75 s
    assert src.advance(0.1) and src.grid.shape == read_map(maps[1]).shape and not src.finished
    maps[2].with_suffix(".pgm").rename(tmp_path / "gone.pgm")  # a later file disappears
    try:
        assert not src.advance(1.0) and src.bad_stages == 1 and src.status() == {"bad_stages": 1}
        assert src.grid.shape == read_map(maps[1]).shape  # the previous stage stays
    finally:
        (tmp_path / "gone.pgm").rename(maps[2].with_suffix(".pgm"))
    assert src.finished


def test_fleet_sources_are_the_robot_directories_in_name_order(maps, tmp_path):
    from remmerg.node.common import NodeUsageError
    from remmerg.node.robot import fleet_sources

    d = _fleet_dir(tmp_path, maps)
    got = fleet_sources(d, None, 2.0)
    assert [r for r, _ in got] == ["ra", "rb", "rc"]
    assert [s.phase for _, s in got] == pytest.approx([0.0, 2 / 3, 4 / 3])
    assert [r for r, _ in fleet_sources(d, 2, 2.0)] == ["ra", "rb"]
    with pytest.raises(NodeUsageError, match="holds 3 robots"):
        fleet_sources(d, 4, 2.0)
    with pytest.raises(NodeUsageError, match="no ROBOT/stage"):
        fleet_sources(d / "final", None, 2.0)


def test_replay_fleet_flags_refuse_a_single_robot_source(tmp_path):
    from remmerg.node.common import NodeUsageError
    from remmerg.node.robot import _parser, config_from_args

    cfg = config_from_args(_parser().parse_args(["--replay-fleet", str(tmp_path), "--robots", "5"]))
    assert (cfg.replay_fleet, cfg.replay_count, cfg.source) == (tmp_path, 5, "replay")
    assert config_from_args(_parser().parse_args([])).count == 1  # the simulated default
    for bad in (["--replay", "x.yaml"], ["--robot", "r0"], ["--source", "sim"], ["--robots", "0"]):
        with pytest.raises(NodeUsageError):
            config_from_args(_parser().parse_args(["--replay-fleet", str(tmp_path), *bad]))


def test_write_fleet_names_stages_in_order_past_99(tmp_path):
    from remmerg.tools.dataset import Fleet, write_fleet

    from remmerg.maps.grid import OccupancyGrid
    from remmerg.maps.transform import Rigid2D
    g = OccupancyGrid.from_states(np.zeros((4, 4), dtype=np.int8), 0.1)
    write_fleet(Fleet({"r": g}, {"r": Rigid2D(0, 0, 0)}, {"r": [g] * 101}), tmp_path)
    names = sorted(p.name for p in (tmp_path / "r").glob("stage_*.yaml"))
    assert names[0] == "stage_000.yaml" and names[-1] == "stage_100.yaml" and len(names) == 101


def test_robot_node_publishes_changes_at_most_at_its_rate(maps, tmp_path):
    node = RobotNode("r0", "f", ReplaySource([maps[0], maps[1]], interval=0.1),
                     VersionCounter(tmp_path / "v"), rate=1.0)
    first = node.tick(0.0, now=100.0)
    assert first is not None and node.version == 0
    assert node.tick(0.2, now=100.2) is None  # changed, but within the 1 s period
    second = node.tick(0.0, now=101.0)
    assert second is not None and node.version == 1
    assert node.tick(5.0, now=110.0) is None  # nothing changed any more
    same = RobotNode("r1", "f", ReplaySource([maps[0], maps[0]], interval=0.1), VersionCounter())
    assert same.tick(0.0, now=0.0) is not None
    assert same.tick(1.0, now=5.0) is None and same.published == 1  # a stage equal to the last
    node.on_own_key("remmerg/f/map/r0", second)  # our own put coming back
    node.on_own_key("remmerg/f/map/r0", b"garbage")
    assert (node.malformed, node.duplicates) == (1, 0)
    other = encode_map("r0", 77, node.source.grid, fleet="f", stamp=0.0)
    node.on_own_key("remmerg/f/map/r0", other)  # someone else uses our id
    assert node.duplicates == 1


def _map(path, robot: str, version: int, fleet: str = "f") -> bytes:
    from remmerg.maps.mapio import read_map

    return encode_map(robot, version, read_map(path), fleet=fleet, stamp=0.0)


def test_merger_node_merges_publishes_and_resumes(maps, tmp_path):
    state = tmp_path / "m.state"
    m = MergeService("f", "m1", state=state, t_max=0.5)
    m.activate()
    for i, p in enumerate(maps):
        assert m.on_map(f"remmerg/f/map/r{i}", _map(p, f"r{i}", 1))
    assert not m.on_map("remmerg/f/map/r0", _map(maps[0], "r0", 1))  # not newer
    versions = []
    for k in range(10):
        payload = m.step(float(k))
        if payload is not None:
            versions.append(decode_tree(payload).version)
    assert versions == sorted(set(versions)) and versions
    tree = decode_tree(m.latest)
    assert tree.largest == 3 and tree.epoch == 1 and set(tree.map_versions) == {"r0", "r1", "r2"}
    assert m.step(100.0) is None  # a finished fleet publishes nothing new
    # a restart resumes: epoch + 1, versions keep growing, nothing lost
    m2 = MergeService("f", "m1", state=state, t_max=0.5)
    m2.activate()
    assert m2.epoch == 2 and m2.engine.missing_maps() == ["r0", "r1", "r2"]
    for i, p in enumerate(maps):
        m2.on_map(f"remmerg/f/map/r{i}", _map(p, f"r{i}", 1))
    t2 = decode_tree(m2.step(0.0))
    assert t2.version > tree.version and t2.summary()["hypotheses"] == tree.summary()["hypotheses"]


def test_merger_node_publishes_inside_an_iteration_and_reserves_versions(maps, tmp_path):
    state = tmp_path / "m.state"
    m = MergeService("f", "m1", state=state, t_max=0.5)
    sent: list[bytes] = []
    files: list[bytes] = []  # the state file as each partial tree goes out

    def publish(tree: bytes) -> None:
        sent.append(tree)
        files.append(state.read_bytes())

    m.publish = publish
    m.activate()
    for i, p in enumerate(maps):
        m.on_map(f"remmerg/f/map/r{i}", _map(p, f"r{i}", 1))
    finals = [m.step(float(k)) for k in range(6)]
    # the first tree comes right after re-evaluation, before any merge attempt ends
    first = decode_tree(sent[0])
    assert first.map_versions == {"r0": 1, "r1": 1, "r2": 1} and not first.hypotheses
    trees = [decode_tree(b) for b in sent + [f for f in finals if f]]
    versions = [decode_tree(b).version for b in sent]
    assert m.partial_trees == len(sent) and versions == sorted(set(versions))
    accepts = sum(e.kind == "accept" for e in m.engine.log)
    grew = [t for t in (decode_tree(b) for b in sent) if t.hypotheses and t.events[-1]["kind"] == "accept"]
    assert accepts == len(grew) >= 1  # a tree right after each accepted merge
    assert max(t.largest for t in trees) == 3
    # killed right after any partial publication, a merger resumes at or above its version
    for i, data in enumerate(files):
        (tmp_path / f"k{i}.state").write_bytes(data)
        m2 = MergeService("f", "m1", state=tmp_path / f"k{i}.state")
        m2.activate()
        assert m2.version >= decode_tree(sent[i]).version


def test_merger_node_drops_malformed_and_misaddressed_maps(maps):
    m = MergeService("f", "m1")
    m.activate()
    assert not m.on_map("remmerg/f/map/r0", b"\x93garbage")
    assert not m.on_map("remmerg/f/map/r1", _map(maps[0], "r0", 1))  # on another robot's key
    assert not m.on_map("remmerg/f/map/r0", _map(maps[0], "r0", 1, fleet="other"))
    m.on_tree("remmerg/f/tree", b"")
    assert m.malformed == 4 and m.maps == {} and m.engine.map_versions() == {}


def _tree(merger_id: str, version: int, epoch: int = 1) -> bytes:
    return encode_tree(fleet="f", merger_id=merger_id, epoch=epoch, version=version, stamp=0.0,
                       summary={"hypotheses": [], "roots": [], "rejected": [], "maps": {}, "largest": 0},
                       map_versions={})


def test_standby_merger_does_nothing_and_two_active_resolve_by_id(maps):
    m = MergeService("f", "m2")
    assert m.on_liveliness("remmerg/f/alive/merger/m1", "put") is None and m.mergers == {"m1"}
    m.on_map("remmerg/f/map/r0", _map(maps[0], "r0", 1))
    assert m.step(0.0) is None and m.iterations == 0  # stand-by: no iteration, no tree
    m.on_tree("remmerg/f/tree", _tree("m1", 41))
    assert m.max_seen == 41
    m.activate()  # the designated one went: take over above every version seen
    assert decode_tree(m.step(0.0)).version == 42
    m.on_tree("remmerg/f/tree", _tree("m3", 50))  # a larger id: it must step down, not us
    assert m.active
    m.on_tree("remmerg/f/tree", _tree("m1", 50))  # a smaller id is active too: we step down
    assert not m.active and m.step(1.0) is None
    twin = MergeService("f", "m1")
    twin.activate()
    twin.on_tree("remmerg/f/tree", _tree("m1", 3, epoch=7))
    assert twin.id_conflicts == 1  # a tree under our own id, of an epoch we never had


def test_liveliness_tracks_robots_and_asks_for_their_maps():
    m = MergeService("f", "m1")
    assert m.on_liveliness("remmerg/f/alive/robot/r7", "put") == "r7"
    assert m.alive == {"r7"}
    assert m.on_liveliness("remmerg/f/alive/robot/r7", "delete") is None and m.alive == set()
    assert m.on_liveliness("remmerg/f/alive/merger/m1", "put") is None and m.mergers == set()
    assert m.on_liveliness("remmerg/f/tree", "put") is None


class _Boom(LocalMerger):
    name = "boom-test"

    def _propose(self, a, b, options):
        raise RuntimeError("a bug in a local merger")


def test_a_failing_local_merger_does_not_stop_the_merger(maps):
    register_merger("boom-test", _Boom)
    m = MergeService("f", "m1", params={"merger": "boom-test"})
    m.activate()
    for i, p in enumerate(maps[:2]):
        m.on_map(f"remmerg/f/map/r{i}", _map(p, f"r{i}", 1))
    assert m.step(0.0) is None and m.iteration_errors == 1
    # back to the last good state, maps still held, no retry until new data
    assert set(m.engine.grids) == {"r0", "r1"} and m.step(1.0) is None
    assert m.iteration_errors == 1 and m.status()["iteration_errors"] == 1


def test_bad_inputs_are_one_line_and_exit_2(tmp_path, capsys):
    from remmerg.node import merge_service_process, robot

    assert robot.main(["--replay", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.yaml" in err[0]
    assert robot.main(["--source", "roomba"]) == 2
    assert "--serial" in capsys.readouterr().err
    bad = tmp_path / "m.state"
    bad.write_bytes(b"garbage")
    assert merge_service_process.main(["--state", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "m.state" in err[0]
    assert robot.main(["--replay", str(tmp_path), "--fleet", "a/b"]) == 2


def test_election_when_every_merger_stands_by():
    m = MergeService("f", "m-a")
    m.on_liveliness("remmerg/f/alive/merger/m-b", "put")
    t0 = m.other_tree_at
    assert not m.should_activate(t0 + 1.0, standby=False, quiet=3.0)  # give others time
    assert m.should_activate(t0 + 3.5, standby=False, quiet=3.0)  # nobody answered: smallest id
    assert not m.should_activate(t0 + 3.5, standby=True, quiet=3.0)  # a configured stand-by waits
    m.on_tree("remmerg/f/tree", _tree("m-b", 5))  # m-b is active after all
    assert not m.should_activate(m.other_tree_at + 1.0, standby=False, quiet=3.0)
    b = MergeService("f", "m-b")
    b.on_liveliness("remmerg/f/alive/merger/m-a", "put")
    assert not b.should_activate(b.other_tree_at + 100.0, standby=False, quiet=3.0)  # larger id
    b.on_liveliness("remmerg/f/alive/merger/m-a", "delete")
    assert b.should_activate(b.other_tree_at, standby=True, quiet=3.0)  # the other one left
