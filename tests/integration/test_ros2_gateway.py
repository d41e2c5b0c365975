"""``remmerg ros2`` over real loopback Zenoh: ROS 2 maps in (both layouts), global map + TF out.

A merger and two gateway processes (zenoh-bridge-ros2dds layout with a namespace
prefix, rmw_zenoh layout on domain 7) run on one fleet. The test process plays
the ROS 2 side: it publishes real OccupancyGrid CDR (encoded by rosbags, from
crops of a map in ../shared/maps) for r0 and r1 through the bridge layout and for
r2 through the rmw layout (with rmw_zenoh's attachment), plus hostile messages,
and reads back what both gateways publish. The global map and TF are checked
against the merger's tree and ``remmerg merge --out`` of the same maps.
"""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext
from remmerg.node.ros2_keys import attachment, make_layout

from remmerg.codec.keys import tree_key
from remmerg.codec.wire import decode_tree
from remmerg.maps import rosmsg
from remmerg.maps.mapio import read_map
from remmerg.maps.render import render_global
from remmerg.maps.transform import Rigid2D

from .conftest import Fleet, free_port, read_json, remmerg, wait_for, write_fleet_maps

pytestmark = [pytest.mark.integration, pytest.mark.slow]

FLEET = "ros2it"
BRIDGE = make_layout("bridge", prefix="bp")
RMW = make_layout("rmw", domain=7)
VIA = {"r0": BRIDGE, "r1": BRIDGE, "r2": RMW}


def _hostile() -> list[tuple[str, bytes]]:
    good = rosmsg.encode_occupancy_grid(read_map_crop())
    ts = rosmsg._store()
    nan = ts.deserialize_cdr(good, rosmsg.OCCUPANCY_GRID)
    nan.info.origin.position.x = float("nan")
    huge = ts.deserialize_cdr(good, rosmsg.OCCUPANCY_GRID)
    huge.info.width = huge.info.height = 1 << 20
    tf = rosmsg.encode_tf([rosmsg.RosTransform("map", "x/map", Rigid2D())])
    return [(BRIDGE.key("/junk/map", rosmsg.OCCUPANCY_GRID), b"\x00\x01\x00\x00garbage"),
            (BRIDGE.key("/wrongtype/map", rosmsg.OCCUPANCY_GRID), tf),
            (BRIDGE.key("/huge/map", rosmsg.OCCUPANCY_GRID),
             bytes(ts.serialize_cdr(huge, rosmsg.OCCUPANCY_GRID))),
            (RMW.key("/nan/map", rosmsg.OCCUPANCY_GRID),
             bytes(ts.serialize_cdr(nan, rosmsg.OCCUPANCY_GRID))),
            (RMW.key("/trunc/map", rosmsg.OCCUPANCY_GRID), good[: len(good) // 2])]


def read_map_crop():
    from remmerg.maps.grid import OccupancyGrid

    return OccupancyGrid.from_states(np.zeros((6, 7), np.int8), 0.1)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2")
    maps = write_fleet_maps(tmp / "maps", n=3)
    fleet = Fleet(tmp, FLEET, maps)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    conf.insert_json5("connect/endpoints", json.dumps([fleet.hub]))
    zenoh.init_log_from_env_or("off")
    session = zenoh.open(conf)
    try:
        fleet.merger()
        for name, layout in (("gw_bridge", BRIDGE), ("gw_rmw", RMW)):
            extra = ["--bridge-prefix", "bp"] if layout.kind == "bridge" else ["--domain", "7"]
            fleet.start(name, remmerg("ros2", "--layout", layout.kind, *extra,
                                      "--status", str(fleet.status_path(name)),
                                      "--fleet", FLEET, "--no-multicast", "--listen",
                                      f"tcp/127.0.0.1:{free_port()}", "--connect", fleet.hub))
        yield fleet, session, {p.stem: read_map(p) for p in maps}
    finally:
        session.close()
        fleet.stop_all()


class Seen:
    """The latest payload received on each key."""

    def __init__(self) -> None:
        self.latest: dict[str, bytes] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        self.latest[str(sample.key_expr)] = sample.payload.to_bytes()


def test_gateways_publish_the_merged_map_and_tf_in_both_layouts(rig, tmp_path):
    fleet, session, grids = rig
    seen = Seen()
    outs = {lay.kind: (lay.key("/remmerg/map", rosmsg.OCCUPANCY_GRID),
                       lay.key("/tf", rosmsg.TF_MESSAGE)) for lay in (BRIDGE, RMW)}
    subs = [session.declare_subscriber(k, seen) for pair in outs.values() for k in pair]
    subs.append(session.declare_subscriber(tree_key(FLEET), seen))
    payloads = {r: rosmsg.encode_occupancy_grid(g, frame_id=f"{r}/map") for r, g in grids.items()}
    pubs = {r: session.declare_publisher(VIA[r].key(f"/{r}/map", rosmsg.OCCUPANCY_GRID))
            for r in grids}
    gid = bytes(range(16))

    def statuses():
        return [fleet.status(n) for n in ("gw_bridge", "gw_rmw")]

    def publish_until_taken():
        # Re-sent until each gateway's subscription is in place (identical maps are
        # deduplicated by the gateway, so re-sending costs the merger nothing).
        for seq, (r, pub) in enumerate(pubs.items()):
            att = attachment(seq, time.time_ns(), gid) if VIA[r].kind == "rmw" else None
            pub.put(payloads[r], attachment=att)
        for key, bad in _hostile():
            session.put(key, bad)
        for name in ("gw_bridge", "gw_rmw"):
            assert fleet.procs[name].alive(), fleet.procs[name].text()[-3000:]
        st = statuses()
        return all(s and set(s["robots"]) >= {"r0", "r1"} for s in st[:1]) and \
            st[1] and "r2" in st[1]["robots"] and all(s["malformed"] >= 2 for s in st if s)

    wait_for(publish_until_taken, 40, "both gateways taking their robots' maps", every=1.0)

    def converged():
        if tree_key(FLEET) not in seen.latest:
            return None
        tree = decode_tree(seen.latest[tree_key(FLEET)])
        roots = {}
        for m, p in tree.maps.items():
            roots.setdefault(p["root"], {})[m] = Rigid2D(p["x"], p["y"], p["yaw"])
        full = [poses for poses in roots.values() if len(poses) == 3]
        if not full:
            return None
        got = {}
        for kind, (mkey, tkey) in outs.items():
            if tkey not in seen.latest or mkey not in seen.latest:
                return None
            trs = {t.child: t.pose for t in rosmsg.decode_tf(seen.latest[tkey])}
            if set(trs) != {f"{m}/map" for m in full[0]} or not all(
                    trs[f"{m}/map"].close_to(p, dist=1e-9, angle=1e-9) for m, p in full[0].items()):
                return None
            grid, frame = rosmsg.decode_occupancy_grid(seen.latest[mkey])
            # The map and the TF are separate messages: wait until the latest map
            # is the one of the latest tree too (the TF can arrive first).
            want = render_global(grids, full[0])
            if not (np.array_equal(grid.states(), want.states())
                    and grid.origin.close_to(want.origin, dist=1e-6, angle=1e-9)):
                return None
            got[kind] = (trs, (grid, frame))
        return full[0], got

    poses, got = wait_for(converged, 120, "the three maps merged and published in both layouts",
                          every=0.5)
    want = render_global(grids, poses)
    for kind, (trs, (grid, frame)) in got.items():
        assert frame == "map", kind
        assert np.array_equal(grid.states(), want.states()), kind
        assert grid.origin.close_to(want.origin, dist=1e-6, angle=1e-9)
        assert all(t.endswith("/map") for t in trs)

    # the same maps offline: `remmerg merge --out` agrees on the poses and the global map
    out = tmp_path / "global"
    r = subprocess.run(remmerg("merge", *map(str, fleet.maps), "--out", str(out), "--json", "-q"),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    (root,) = [x for x in doc["roots"] if sum(p["root"] == x for p in doc["maps"].values()) == 3]
    # the roots' frames may differ (each is its first map's): compare through r0. The live
    # merger (time budget, maps quantised on the wire) may settle a few cells away from
    # the offline run: the exact checks are the ones against its own tree above.
    off = {m: Rigid2D(p["x"], p["y"], p["yaw"]) for m, p in doc["maps"].items()}
    in_live = {m: poses["r0"] @ off["r0"].inverse() @ off[m] for m in off}
    for m in off:
        assert in_live[m].close_to(poses[m], dist=0.5, angle=0.06), (m, in_live[m], poses[m])
    grid = got["bridge"][1][0]
    offline = read_map(out / f"{root}.yaml")
    assert abs(offline.known_count() - grid.known_count()) <= 0.05 * grid.known_count()

    # hostile input was counted and dropped; both gateways are still up with their robots
    for name, st in zip(("gw_bridge", "gw_rmw"), statuses(), strict=True):
        assert fleet.procs[name].alive(), fleet.logs()
        assert st["malformed"] >= 2 and st["dropped"].get("malformed", 0) >= 2, st
    for s in subs:
        s.undeclare()


def test_global_map_is_latched_and_rmw_graph_lists_the_topics(rig):
    fleet, session, _ = rig
    wait_for(lambda: all((fleet.status(n) or {}).get("published") for n in ("gw_bridge", "gw_rmw")),
             120, "both gateways publishing")
    # bridge layout: a late subscriber's query is answered with the last global map
    key = BRIDGE.key("/remmerg/map", rosmsg.OCCUPANCY_GRID)
    replies = wait_for(lambda: [r.ok.payload.to_bytes() for r in session.get(key, timeout=3.0)
                                if r.ok is not None], 20, "a reply to a late query")
    grid, frame = rosmsg.decode_occupancy_grid(replies[0])
    assert frame == "map" and grid.known_count() > 0
    # rmw layout: an advanced subscriber with history (rmw_zenoh's transient local) gets it
    got = Seen()
    late = zenoh.ext.declare_advanced_subscriber(
        session, RMW.key("/remmerg/map", rosmsg.OCCUPANCY_GRID), got,
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
    wait_for(lambda: got.latest, 20, "the cached global map for a late advanced subscriber")
    late.undeclare()
    # rmw_zenoh's graph: the gateway node and its publishers, with the computed type hashes
    tokens = wait_for(lambda: [str(r.ok.key_expr) for r in
                               session.liveliness().get("@ros2_lv/7/**", timeout=3.0)
                               if r.ok is not None], 20, "rmw graph tokens")
    mp = [t for t in tokens if "/MP/" in t]
    assert any("/NN/%/%/remmerg_gateway" in t for t in tokens), tokens
    assert any(f"/%remmerg%map/nav_msgs::msg::dds_::OccupancyGrid_/"
               f"{rosmsg.type_hash(rosmsg.OCCUPANCY_GRID)}/" in t for t in mp), mp
    assert any(f"/%tf/tf2_msgs::msg::dds_::TFMessage_/{rosmsg.type_hash(rosmsg.TF_MESSAGE)}/" in t
               for t in mp), mp
    assert any("/MS/" in t and "%r2%map" in t for t in tokens), tokens


def test_gateway_stops_cleanly_on_sigterm(rig):
    fleet, _, _ = rig
    st = read_json(fleet.status_path("gw_rmw"))
    assert st is not None and st["layout"] == "rmw"
    assert fleet.procs["gw_rmw"].stop() == 0, fleet.procs["gw_rmw"].text()[-2000:]
