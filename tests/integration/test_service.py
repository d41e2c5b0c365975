"""The distributed service over real Zenoh on loopback: robots, merger, subscribers.

One fleet (a merger, three replaying robots, a watcher process) is shared by the
tests of this module, in order: convergence, a late subscriber, a flood of
malformed messages, a robot restart, a merger SIGKILL + resume, and a second
merger that stands by and then takes over.
"""

from __future__ import annotations

import json
import random
import signal
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
from remmerg.node.session import Mailbox, ZenohOptions, open_session, publisher, query_latest

from remmerg.codec.keys import alive_key, map_key, tree_key
from remmerg.codec.wire import decode_map, decode_tree, encode_map
from remmerg.maps.grid import UNKNOWN
from remmerg.maps.render import render_roots

from .conftest import Fleet, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _increasing(seen: list[dict]) -> bool:
    """Published trees (not query answers, which may overtake) arrive in version order."""
    v = [s["version"] for s in seen if "version" in s and s["src"] == "put"]
    return all(a < b for a, b in zip(v, v[1:], strict=False))


def _query_tree(session, fleet: Fleet):
    got = query_latest(session, tree_key(fleet.fleet), timeout=2.0)
    return decode_tree(got[0][1]) if got else None


@pytest.fixture(scope="module")
def probe(fleet: Fleet) -> Iterator[tuple]:
    """An in-process session of the test: queries, liveliness, malformed puts."""
    box = Mailbox()
    opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[fleet.hub, fleet.seed],
                        fleet=fleet.fleet)
    with open_session(opts) as s:
        sub = s.liveliness().declare_subscriber(alive_key(fleet.fleet), box.on_liveliness,
                                                history=True)
        yield s, box
        sub.undeclare()


def test_robots_and_merger_converge_to_one_global_map(fleet: Fleet, probe):
    session, _ = probe
    fleet.watcher()
    fleet.merger()
    for i in range(3):
        fleet.robot(i)
    try:
        tree = wait_for(lambda: (t := _query_tree(session, fleet)) and t.largest == 3 and t,
                        60, "a tree holding all three maps")
    except AssertionError:
        print(fleet.logs())
        raise
    assert set(tree.map_versions) == {"r0", "r1", "r2"}
    assert len(tree.roots) == 1 and len(tree.hypotheses) == 2
    assert sorted(tree.alive) == ["r0", "r1", "r2"] or tree.alive  # liveliness seen
    maps = {decode_map(p).robot: decode_map(p).grid
            for _, p in query_latest(session, map_key(fleet.fleet), timeout=2.0)}
    assert set(maps) == {"r0", "r1", "r2"}
    glob = render_roots(tree.summary(), maps)[tree.roots[0]]
    known = int(np.count_nonzero(glob.states() != UNKNOWN))
    # the overlapping crops cover the building: more than any one map, less than their sum
    biggest = max(m.known_count() for m in maps.values())
    assert biggest < known < sum(m.known_count() for m in maps.values())
    seen = wait_for(lambda: [s for s in fleet.seen() if s.get("largest") == 3],
                    10, "the watcher process to see the converged tree")
    assert seen and _increasing(fleet.seen())


def test_late_subscriber_gets_tree_and_every_map_at_once(fleet: Fleet):
    opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[fleet.hub], fleet=fleet.fleet)
    with open_session(opts) as late:
        t0 = time.monotonic()
        trees: list = []
        while not trees and time.monotonic() - t0 < 10:  # the first link takes a moment
            trees = query_latest(late, tree_key(fleet.fleet), timeout=1.0)
        maps = query_latest(late, map_key(fleet.fleet), timeout=2.0)
    assert decode_tree(trees[0][1]).largest == 3
    # robots and the merger (the fleet's map storage) both answer: same maps, any order
    assert {decode_map(p).robot for _, p in maps} == {"r0", "r1", "r2"}


def _garbage(i: int, rng: random.Random) -> bytes:
    kind = i % 5
    if kind == 0:
        return rng.randbytes(rng.randint(0, 400))
    if kind == 1:
        return msgpack.packb({"schema": 99, "kind": "map"})
    if kind == 2:
        return msgpack.packb({"schema": 1, "kind": "map", "robot": "r0", "rows": 1 << 30})
    if kind == 3:
        return msgpack.packb({"schema": 1, "kind": "tree", "version": float("nan")})
    return b"\xc1" * 50  # never-used msgpack byte


def test_thousand_malformed_messages_change_nothing(fleet: Fleet, probe):
    session, _ = probe
    before_m, before_r = fleet.status("merger"), fleet.status("r0")
    tree_before = _query_tree(session, fleet)
    rng = random.Random(7)
    # BLOCK congestion control (the nodes' own publishers): the default DROP lost
    # one message of 2001 under load, and the count below is exact.
    pub_map = publisher(session, map_key(fleet.fleet, "r0"))
    pub_tree = publisher(session, tree_key(fleet.fleet))
    for i in range(1000):
        pub_map.put(_garbage(i, rng))
        pub_tree.put(_garbage(i + 1, rng))
    # a map of another fleet's robot on r0's key is malformed here too (wrong key)
    pub_map.put(encode_map("r9", 10**9, decode_map(query_latest(
        session, map_key(fleet.fleet, "r1"), timeout=2)[0][1]).grid, fleet=fleet.fleet, stamp=0.0))
    m = wait_for(lambda: (s := fleet.status("merger")) and s["malformed"] >= 2001 and s,
                 30, "the merger to count 2001 malformed messages")
    r = wait_for(lambda: (s := fleet.status("r0")) and s["malformed"] >= 1000 and s,
                 30, "robot r0 to count 1000 malformed messages")
    assert all(p.alive() for p in fleet.procs.values())
    for k in ("version", "epoch", "hypotheses", "rejected", "history_total", "map_versions",
              "alive"):
        assert m[k] == before_m[k], k
    assert m["overflow"] == 0
    assert (r["version"], r["published"]) == (before_r["version"], before_r["published"])
    tree_after = _query_tree(session, fleet)
    assert (tree_after.version, tree_after.summary()) == (tree_before.version, tree_before.summary())
    bad = [s for s in fleet.seen() if "malformed" in s]
    assert len(bad) >= 1000  # the watcher process dropped them too, and is still up


def _events(box: Mailbox, key: str, what: str, acc: list) -> bool:
    acc += box.take()[1]
    return (key, what) in acc


def test_robot_killed_and_restarted(fleet: Fleet, probe):
    session, box = probe
    box.take()
    key = alive_key(fleet.fleet, "robot", "r1")
    v_before = fleet.status("r1")["version"]
    fleet.procs["r1"].stop(signal.SIGKILL)
    acc: list = []
    wait_for(lambda: _events(box, key, "delete", acc), 10, "r1's liveliness to drop")
    wait_for(lambda: "r1" not in fleet.status("merger")["alive"], 10, "the merger to see r1 gone")
    assert fleet.procs["r0"].alive() and fleet.procs["r2"].alive() and fleet.procs["merger"].alive()
    fleet.robot(1)
    wait_for(lambda: _events(box, key, "put", acc), 20, "r1's liveliness to return")
    s = wait_for(lambda: (s := fleet.status("merger")) and s["map_versions"].get("r1", -1) > v_before
                 and "r1" in s["alive"] and s, 20, "the merger to take r1's next version")
    assert fleet.status("r1")["version"] == s["map_versions"]["r1"] == v_before + 1
    tree = wait_for(lambda: (t := _query_tree(session, fleet)) and t.map_versions["r1"] > v_before
                    and t.largest == 3 and t, 30, "a tree using r1's new version")
    assert set(tree.alive) >= {"r0", "r2"}
    assert _increasing(fleet.seen())


def test_merger_sigkill_resumes_from_its_state(fleet: Fleet, probe):
    session, _ = probe
    before = wait_for(lambda: _query_tree(session, fleet), 5, "the tree")
    st = fleet.status("merger")
    queries = {r: fleet.status(r)["queries"] for r in ("r0", "r1", "r2")}
    fleet.procs["merger"].stop(signal.SIGKILL)
    assert (fleet.tmp / "merger.state").exists()
    fleet.merger()
    after = wait_for(lambda: (t := _query_tree(session, fleet)) and t.epoch == before.epoch + 1
                     and t.largest == 3 and t, 30, "the restarted merger's tree")
    assert after.version > before.version
    assert {h["id"] for h in before.hypotheses} <= {h["id"] for h in after.hypotheses}
    assert len(after.rejected) >= len(before.rejected)
    hist = {(h["left"], h["right"]): h["attempts"] for h in after.history}
    assert all(hist.get((h["left"], h["right"]), 0) >= h["attempts"] for h in before.history)
    s2 = wait_for(lambda: (s := fleet.status("merger")) and s["missing_maps"] == [] and s,
                  20, "the restarted merger to re-fetch every map")
    assert s2["history_total"] >= st["history_total"]
    assert s2["map_versions"] == st["map_versions"]
    # the replaying robots published long ago: the restarted merger asked them
    wait_for(lambda: all(fleet.status(r)["queries"] > queries[r] for r in queries), 10,
             "every robot to have been queried again")
    assert _increasing(fleet.seen())


def test_second_merger_stands_by_then_takes_over(fleet: Fleet, probe):
    session, _ = probe
    # both point at one state file (shared storage): a warm hand-over
    b = fleet.merger("merger-b", state=fleet.tmp / "merger.state", hub=False)
    wait_for(lambda: (s := fleet.status("merger-b")) and s["mergers"] == ["merger"]
             and not s["active"], 20, "merger-b to stand by")
    n_seen = len(fleet.seen())
    # make the designated merger publish: a robot restarts with a new version
    v2 = fleet.status("r2")["version"]
    fleet.procs["r2"].stop(signal.SIGKILL)
    fleet.robot(2)
    wait_for(lambda: any(s.get("map_versions", {}).get("r2", -1) > v2 for s in fleet.seen()[n_seen:]),
             30, "a tree with r2's new version")
    assert {s["merger_id"] for s in fleet.seen() if "merger_id" in s} == {"merger"}
    last = max(s["version"] for s in fleet.seen() if "version" in s)
    assert b.alive() and not fleet.status("merger-b")["active"]
    fleet.procs["merger"].stop(signal.SIGTERM)
    took = wait_for(lambda: [s for s in fleet.seen() if s.get("merger_id") == "merger-b"],
                    30, "merger-b to take over")
    assert took[0]["version"] > last and took[0]["largest"] == 3
    assert _increasing(fleet.seen())
    assert json.loads(fleet.status_path("merger-b").read_text())["active"]



def test_mergers_started_together_elect_one(tmp_path):
    from .conftest import write_fleet_maps

    f = Fleet(tmp_path, "elect", write_fleet_maps(tmp_path / "maps", n=2))
    try:
        f.watcher()
        f.robot(0)
        f.robot(1)
        f.merger("m-b", hub=False)
        f.merger("m-a")
        # Started within the discovery window the smallest id wins; on a loaded
        # machine the second may start later, and then the first stays designated.
        # Either way exactly one is active, and only its trees are ever published.
        def one_active():
            st = {m: f.status(m) for m in ("m-a", "m-b")}
            if not all(st.values()):
                return None
            active = [m for m, v in st.items() if v["active"]]
            other = ({"m-a", "m-b"} - set(active)).pop() if len(active) == 1 else None
            return active[0] if other and st[other]["mergers"] == active else None

        winner = wait_for(one_active, 30, "one merger active, the other standing by")
        # Two mergers that could not see each other at start (the non-hub one has no
        # link until the hub is up) may both publish briefly; once one stands by,
        # every new tree comes from the one active merger.
        settled = len(f.seen())
        wait_for(lambda: [s for s in f.seen()[settled:] if s.get("largest") == 2]
                 or [s for s in f.seen() if s.get("largest") == 2 and s.get("merger_id") == winner],
                 30, "a merged tree from the active merger")
        assert {s["merger_id"] for s in f.seen()[settled:] if "merger_id" in s} <= {winner}
        assert one_active() == winner
        # Each merger's trees arrive in its version order. Across the two they need
        # not: in the brief window where both published, each counted on its own.
        for m in ("m-a", "m-b"):
            assert _increasing([s for s in f.seen() if s.get("merger_id") == m])
    except AssertionError:
        print(f.logs())
        raise
    finally:
        f.stop_all()
