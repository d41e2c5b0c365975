"""ROS messages and bags: OccupancyGrid/TF CDR through rosbags, and ``remmerg merge BAG``.

Bags are written here with rosbags' writers (rosbag2 MCAP and sqlite3, ROS 1), from
the staged fleet of test_engine, and merged; the output must equal the staged
directories' output exactly.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from remmerg.tools import cmd_merge
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from test_cli_merge import grid_merger, staged_fleet  # noqa: F401 - fixture

from remmerg.errors import MapFormatError
from remmerg.maps import rosmsg
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import read_map, write_map
from remmerg.maps.rosbag import read_bag
from remmerg.maps.transform import Rigid2D

ROS2 = get_typestore(Stores.ROS2_JAZZY)
ROS1 = get_typestore(Stores.ROS1_NOETIC)


ORIGIN = Rigid2D(1.5, -2.0, 0.3)


def _grid(seed: int = 0, shape=(30, 40)) -> OccupancyGrid:
    s = np.random.default_rng(seed).choice([-1, 0, 100], size=shape).astype(np.int8)
    return OccupancyGrid.from_states(s, 0.05, ORIGIN)


# -- messages -----------------------------------------------------------------------
def test_occupancy_grid_cdr_round_trip_keeps_cells_rows_and_origin():
    g = _grid()
    raw = rosmsg.encode_occupancy_grid(g, frame_id="robot1/map", stamp=12.25)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    back, frame = rosmsg.decode_occupancy_grid(raw)
    assert frame == "robot1/map"
    assert np.array_equal(back.states(), g.states()) and back.resolution == 0.05
    assert back.origin.close_to(g.origin, dist=1e-9, angle=1e-9)
    msg = ROS2.deserialize_cdr(raw, rosmsg.OCCUPANCY_GRID)
    # row 0 of the message is the grid's bottom row (row 0), not the image's top row
    assert np.array_equal(np.asarray(msg.data)[:40], g.states()[0])
    assert (msg.info.width, msg.info.height) == (40, 30)


def test_intermediate_values_split_by_map_server_thresholds():
    msg = ROS2.deserialize_cdr(rosmsg.encode_occupancy_grid(_grid(shape=(1, 8))),
                               rosmsg.OCCUPANCY_GRID)
    msg.data = np.array([-1, 0, 19, 20, 65, 66, 99, 100], np.int8)
    g = rosmsg.grid_from_message(msg)
    assert g.states()[0].tolist() == [-1, 0, 0, -1, -1, 100, 100, 100]


def test_type_hashes_are_recomputed_from_the_definitions():
    # The RIHS01 hashes the rmw layout puts in its keys, recomputed by rosbags from the
    # message definitions of Jazzy (and Humble's store, which gives the same value).
    for store in (Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY, Stores.ROS2_KILTED):
        ts = get_typestore(store)
        assert ts.hash_rihs01(rosmsg.OCCUPANCY_GRID) == rosmsg.type_hash(rosmsg.OCCUPANCY_GRID)
        assert ts.hash_rihs01(rosmsg.TF_MESSAGE) == rosmsg.type_hash(rosmsg.TF_MESSAGE)
    assert rosmsg.type_hash(rosmsg.OCCUPANCY_GRID).startswith("RIHS01_")
    assert rosmsg.dds_type_name(rosmsg.TF_MESSAGE) == "tf2_msgs::msg::dds_::TFMessage_"


def test_tf_round_trip():
    trs = [rosmsg.RosTransform("map", "robot1/map", Rigid2D(1.0, -2.0, 2.5), 7.5)]
    (back,) = rosmsg.decode_tf(rosmsg.encode_tf(trs))
    assert (back.parent, back.child, back.stamp) == ("map", "robot1/map", 7.5)
    assert back.pose.close_to(trs[0].pose, dist=1e-12, angle=1e-12)


@pytest.mark.parametrize("topic,mid", [("/robot1/map", "robot1"), ("/map", "map"),
                                       ("/a/b/grid", "a_b_grid"), ("robot2/map", "robot2")])
def test_topic_map_ids(topic, mid):
    assert rosmsg.topic_map_id(topic) == mid


def _mutated(**info) -> bytes:
    msg = ROS2.deserialize_cdr(rosmsg.encode_occupancy_grid(_grid(shape=(4, 5))),
                               rosmsg.OCCUPANCY_GRID)
    for k, v in info.items():
        obj, _, attr = k.rpartition("__")
        target = msg.info
        for part in obj.split("__") if obj else []:
            target = getattr(target, part)
        setattr(target, attr, v)
    return bytes(ROS2.serialize_cdr(msg, rosmsg.OCCUPANCY_GRID))


@pytest.mark.parametrize("payload,needle", [
    (b"", "encapsulation"),
    (b"\x00\x01\x00\x00\x01\x02", "malformed"),
    (rosmsg.encode_occupancy_grid(_grid())[:-9], "malformed"),
    (rosmsg.encode_tf([rosmsg.RosTransform("map", "r/map", Rigid2D())]), "malformed"),
    (_mutated(width=1 << 20, height=1 << 20), "exceeds"),
    (_mutated(width=6), "cells for a"),
    (_mutated(origin__position__x=math.nan), "not finite"),
    (_mutated(origin__orientation__w=math.nan), "not finite"),
    (_mutated(origin__orientation__x=0.7, origin__orientation__w=0.7), "rotation about z"),
    (_mutated(resolution=0.0), "resolution"),
])
def test_malformed_messages_raise_one_clear_error(payload, needle):
    with pytest.raises(rosmsg.RosMessageError, match=needle):
        rosmsg.decode_occupancy_grid(payload)


# -- bags ---------------------------------------------------------------------------
def _stages(dirs: list[Path]) -> dict[str, list[OccupancyGrid]]:
    return {d.name: [read_map(p) for p in sorted(d.glob("*.yaml"))] for d in dirs}


def write_rosbag2(path: Path, fleet: dict[str, list[OccupancyGrid]], plugin: StoragePlugin,
                  *, extra: bool = True) -> Path:
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {r: w.add_connection(f"/{r}/map", rosmsg.OCCUPANCY_GRID, typestore=ROS2)
                 for r in fleet}
        if extra:  # a topic of another type is ignored
            chatter = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ROS2)
            w.write(chatter, 1, bytes(ROS2.serialize_cdr(
                ROS2.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")))
        for k in range(max(map(len, fleet.values()))):
            for i, (r, grids) in enumerate(fleet.items()):
                if k < len(grids):
                    raw = rosmsg.encode_occupancy_grid(grids[k], frame_id=f"{r}/map", stamp=k)
                    w.write(conns[r], k * 10**9 + i, raw)
    return path


def write_rosbag1(path: Path, fleet: dict[str, list[OccupancyGrid]]) -> Path:
    typ = "nav_msgs/msg/OccupancyGrid"
    with Writer1(path) as w:
        conns = {r: w.add_connection(f"/{r}/map", typ, typestore=ROS1) for r in fleet}
        for k in range(max(map(len, fleet.values()))):
            for i, (r, grids) in enumerate(fleet.items()):
                if k < len(grids):
                    msg = rosmsg.occupancy_grid_message(grids[k], store=ROS1, stamp=k)
                    w.write(conns[r], k * 10**9 + i, ROS1.serialize_ros1(msg, typ))
    return path


def _merge_json(capsys, inputs: list[Path], *extra: str) -> dict:
    assert cmd_merge.main([str(p) for p in inputs] + ["--json", "--merger", "grid", "-q",
                                                       "--steps", "3", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_bags_merge_exactly_like_the_staged_directories(tmp_path, capsys):
    dirs = staged_fleet(tmp_path / "fleet")
    fleet = _stages(dirs)
    want = _merge_json(capsys, dirs)
    assert want["largest"] >= 2  # merging happened (the point is below: bags == directories)
    mcap = write_rosbag2(tmp_path / "mcap_bag", fleet, StoragePlugin.MCAP)
    sqlite = write_rosbag2(tmp_path / "sqlite_bag", fleet, StoragePlugin.SQLITE3)
    ros1 = write_rosbag1(tmp_path / "fleet.bag", fleet)
    lone = next(mcap.glob("*.mcap"))
    for bag in (mcap, sqlite, ros1, lone, next(sqlite.glob("*.db3"))):
        assert _merge_json(capsys, [bag]) == want, bag
    # --topics keeps a subset; a bag and staged directories mix
    part = _merge_json(capsys, [mcap, dirs[2]], "--topics", "^/(A|B)/")
    assert part == want


def test_read_bag_stages_in_time_order(tmp_path):
    fleet = {"r": [_grid(0), _grid(1, shape=(10, 12))]}
    (robot,) = read_bag(write_rosbag2(tmp_path / "b", fleet, StoragePlugin.MCAP))
    assert (robot.robot, robot.topic, len(robot.stages)) == ("r", "/r/map", 2)
    assert [g.shape for g in robot.stages] == [(30, 40), (10, 12)]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "remmerg.tools.cli", *args],
                          capture_output=True, text=True, timeout=60)


def test_bag_without_occupancy_grid_exits_2_with_one_line(tmp_path):
    bag = tmp_path / "talk"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ROS2)
        w.write(c, 1, bytes(ROS2.serialize_cdr(ROS2.types["std_msgs/msg/String"](data="x"),
                                               "std_msgs/msg/String")))
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    for path, needle in ((bag, "no nav_msgs/msg/OccupancyGrid topic"), (junk, "not a readable")):
        r = _cli("merge", str(path), "--json")
        assert r.returncode == 2 and r.stdout == ""
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0], r.stderr


def test_bag_with_a_bad_map_message_exits_2_naming_the_topic(tmp_path, capsys):
    g = _grid(shape=(4, 5))
    msg = rosmsg.occupancy_grid_message(g)
    msg.info.origin.position.y = math.nan
    bag = tmp_path / "nan"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = w.add_connection("/r1/map", rosmsg.OCCUPANCY_GRID, typestore=ROS2)
        w.write(c, 5, bytes(ROS2.serialize_cdr(msg, rosmsg.OCCUPANCY_GRID)))
    assert cmd_merge.main([str(bag), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/r1/map" in err[0] and "not finite" in err[0]


def test_write_map_of_a_bag_stage_is_a_valid_map(tmp_path):
    (robot,) = read_bag(write_rosbag1(tmp_path / "one.bag", {"x": [_grid(3)]}))
    back = read_map(write_map(robot.stages[0], tmp_path / "x.yaml"))
    assert np.array_equal(back.states(), _grid(3).states())


def test_robot_replay_source_replays_one_topic_of_a_bag(tmp_path):
    from remmerg.node.sources import ReplaySource

    fleet = {"r": [_grid(0), _grid(1)], "s": [_grid(2)]}
    bag = write_rosbag2(tmp_path / "b", fleet, StoragePlugin.SQLITE3)
    with pytest.raises(MapFormatError, match="pick one with --topic"):
        ReplaySource([bag])
    src = ReplaySource([bag], interval=1.0, topic="^/r/")
    assert src.name_hint == "r" and src.advance(0.0)
    assert np.array_equal(src.grid.states(), _grid(0).states())
    assert src.advance(1.0) and src.finished
    assert np.array_equal(src.grid.states(), _grid(1).states())


def test_gateway_logic_counts_hostile_messages_and_keeps_its_state():
    from remmerg.node.ros2_gateway import Ros2Gateway
    from remmerg.node.ros2_keys import make_layout

    from remmerg.codec.wire import decode_map, encode_tree

    lay = make_layout("bridge", prefix="p")
    gw = Ros2Gateway("f", lay)
    good = rosmsg.encode_occupancy_grid(_grid(0))
    robot, msg = gw.on_ros_map("p/robot1/map", good)
    assert robot == "robot1" and decode_map(msg).robot == "robot1"
    assert gw.on_ros_map("p/robot1/map", good) is None  # the same map again: not re-sent
    assert gw.on_ros_map("p/remmerg/map", good) is None  # our own output is not a robot
    assert gw.on_ros_map("q/robot1/map", good) is None   # outside the prefix
    for bad in (b"junk", good[:40], rosmsg.encode_tf([])):
        assert gw.on_ros_map("p/robot2/map", bad) is None
    assert gw.malformed["malformed"] == 3 and set(gw.maps) == {"robot1"}
    tree = encode_tree(fleet="f", merger_id="m", epoch=1, version=3, stamp=0.0,
                       map_versions={"robot1": 1},
                       summary={"hypotheses": [], "roots": ["robot1"], "rejected": [],
                                "maps": {"robot1": {"root": "robot1", "x": 0.0, "y": 0.0,
                                                    "yaw": 0.0}}, "largest": 1})
    gw.on_tree("t", tree)
    out = gw.outputs(5.0)
    assert out is not None and out.root == "robot1"
    assert [(t.parent, t.child) for t in out.transforms] == [("map", "robot1/map")]
    from remmerg.maps.render import render_global

    want = render_global({"robot1": _grid(0)}, {"robot1": Rigid2D()})  # axis-aligned canvas
    assert np.array_equal(rosmsg.decode_occupancy_grid(out.map_cdr)[0].states(), want.states())
    assert gw.outputs(6.0) is None  # nothing changed
