"""``remmerg ros2``: the gateway between a ROS 2 fleet and a remmerg fleet, over Zenoh.

In: every ``nav_msgs/msg/OccupancyGrid`` on a ``.../map`` topic, in the layout of
zenoh-bridge-ros2dds (``[P/]robot1/map``) or of rmw_zenoh
(``DOMAIN/robot1/map/TYPE/HASH``; see :mod:`remmerg.node.ros2_keys`). Each topic
becomes one remmerg robot (``/robot1/map`` -> ``robot1``), found as its first
message arrives: the gateway publishes its map on ``remmerg/FLEET/map/robot1``,
answers queries there and declares the robot's liveliness token, as a robot node
does, so the fleet's merger takes it in.

Out: from the merger's tree and every robot's map, the global map of the largest
root as an OccupancyGrid on ``/remmerg/map`` (latched: a queryable and an advanced
publisher's cache give a late subscriber the last one) and TF on ``/tf``
(``map`` -> ``<robot>/map`` for every robot of that root; ``map`` is the frame of
the root's first map), both in the chosen layout. With ``rmw`` it also declares
the node, its publishers and its subscriptions in rmw_zenoh's graph.

Malformed or hostile messages (bad CDR, wrong type, absurd sizes, NaN origin) are
counted by reason, logged and dropped; the gateway keeps its state and runs on.
The logic is :class:`Ros2Gateway` (free of Zenoh); :func:`run` is the process.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from remmerg.codec.keys import alive_key, check_chunk, map_key, robot_of_key, tree_key
from remmerg.codec.wire import decode_map, decode_tree, encode_map
from remmerg.errors import RemmergError
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.render import render_global
from remmerg.maps.rosmsg import (
    OCCUPANCY_GRID,
    TF_MESSAGE,
    RosMessageError,
    RosTransform,
    decode_occupancy_grid,
    encode_occupancy_grid,
    encode_tf,
    topic_map_id,
    type_hash,
)
from remmerg.maps.transform import Rigid2D

from .common import NodeUsageError, run_cli, setup_logging, stop_on_signals
from .persist import VersionCounter, atomic_write
from .ros2_keys import QOS_LATCHED, QOS_TF, Layout, attachment, make_layout
from .session import (
    Mailbox,
    ZenohOptions,
    add_zenoh_args,
    open_session,
    publisher,
    zenoh_config,
    zenoh_options,
)

__all__ = ["GatewayConfig", "Ros2Gateway", "run", "main"]

log = logging.getLogger("remmerg.ros2")

MAP_TOPIC, TF_TOPIC = "/remmerg/map", "/tf"


@dataclass
class GatewayConfig:
    """What ``remmerg ros2`` does (``main`` builds it from the command line)."""

    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    layout: str = "bridge"
    domain: int = 0
    bridge_prefix: str = ""
    status: Path | None = None
    duration: float | None = None
    period: float = 0.2


@dataclass(frozen=True)
class Outputs:
    """What the gateway publishes to ROS: the global map and TF, in CDR."""

    root: str
    grid: OccupancyGrid
    map_cdr: bytes
    tf_cdr: bytes
    transforms: tuple[RosTransform, ...]


class Ros2Gateway:
    """The gateway's state and rules, free of Zenoh (tests drive it in-process)."""

    def __init__(self, fleet: str, layout: Layout, versions: VersionCounter | None = None) -> None:
        self.fleet, self.layout = fleet, layout
        self.versions = versions or VersionCounter(None)
        self.maps: dict[str, OccupancyGrid] = {}   # every robot's latest map (ours and others')
        self.ours: dict[str, bytes] = {}           # robot -> latest remmerg map payload we sent
        self.topics: dict[str, str] = {}           # robot -> its ROS topic
        self.tree: Any = None
        self.malformed: Counter[str] = Counter()
        self.received = 0
        self.published = 0
        self._digest = b""
        self._hash_warned: set[str] = set()
        self._seen: dict[str, bytes] = {}

    def _drop(self, reason: str, key: str, detail: str) -> None:
        self.malformed[reason] += 1
        n = sum(self.malformed.values())
        if n <= 20 or n % 100 == 0:
            log.warning("dropped message #%d on %s (%s): %s", n, key, reason, detail)

    def on_ros_map(self, key: str, payload: bytes) -> tuple[str, bytes] | None:
        """A robot's OccupancyGrid; the remmerg map message to publish for it, or None."""
        topic = self.layout.topic_of(key)
        if topic is None:
            return None
        h = self.layout.hash_of(key)
        if h is not None and h != type_hash(OCCUPANCY_GRID) and h not in self._hash_warned:
            self._hash_warned.add(h)  # Humble's "TypeHashNotSupported", or another definition
            log.warning("%s: type hash %s is not Jazzy's %s; reading it anyway", key, h,
                        type_hash(OCCUPANCY_GRID))
        try:
            robot = check_chunk(topic_map_id(topic), "robot id")
            grid, _frame = decode_occupancy_grid(payload)
        except (RosMessageError, ValueError) as exc:
            self._drop("malformed" if isinstance(exc, RosMessageError) else "name", key, str(exc))
            return None
        if self.topics.setdefault(robot, topic) != topic:
            self._drop("conflict", key, f"map id {robot!r} is already {self.topics[robot]}")
            return None
        if robot not in self.ours and robot in self.maps:
            self._drop("conflict", key, f"a remmerg robot {robot!r} already publishes that map")
            return None
        self.received += 1
        digest = hashlib.blake2b(grid.logodds.tobytes() + repr((grid.shape, grid.resolution,
                                 grid.origin)).encode(), digest_size=16).digest()
        if self._seen.get(robot) == digest:  # the same map again (a re-sent latched one)
            return None
        self._seen[robot] = digest
        msg = encode_map(robot, self.versions.next(), grid, fleet=self.fleet, stamp=time.time())
        self.maps[robot], self.ours[robot] = grid, msg
        return robot, msg

    def on_fleet_map(self, key: str, payload: bytes) -> None:
        """A remmerg robot's map (ours come back too: skipped)."""
        if robot_of_key(key) in self.ours:
            return
        try:
            m = decode_map(payload)
        except RemmergError as exc:
            self._drop("fleet-map", key, str(exc))
            return
        if m.robot not in self.ours:
            self.maps[m.robot] = m.grid

    def on_tree(self, key: str, payload: bytes) -> None:
        """The merger's tree; an older one than the one held is ignored."""
        try:
            t = decode_tree(payload)
        except RemmergError as exc:
            self._drop("tree", key, str(exc))
            return
        if self.tree is None or (t.epoch, t.version) > (self.tree.epoch, self.tree.version):
            self.tree = t

    def largest_root(self) -> tuple[str, dict[str, Rigid2D]] | None:
        """The root holding the most maps (first of the tree's roots on a tie) and its poses."""
        if self.tree is None:
            return None
        members: dict[str, dict[str, Rigid2D]] = {}
        for mid, p in self.tree.maps.items():
            members.setdefault(str(p["root"]), {})[mid] = Rigid2D(p["x"], p["y"], p["yaw"])
        roots = [r for r in self.tree.roots if r in members]
        if not roots:
            return None
        best = max(roots, key=lambda r: len(members[r]))
        return best, members[best]

    def outputs(self, stamp: float) -> Outputs | None:
        """The global map and TF when they changed since the last call, else None."""
        got = self.largest_root()
        if got is None:
            return None
        root, poses = got
        present = {m: self.maps[m] for m in poses if m in self.maps}
        if not present:
            return None
        h = hashlib.blake2b(repr((root, sorted(poses.items()))).encode(), digest_size=16)
        for m in sorted(present):
            h.update(m.encode())
            h.update(present[m].logodds.tobytes())
        if h.digest() == self._digest:
            return None
        try:
            grid = render_global(present, {m: poses[m] for m in present})
        except RemmergError as exc:
            self._drop("render", root, str(exc))
            return None
        self._digest = h.digest()
        trs = tuple(RosTransform("map", f"{m}/map", poses[m], stamp)
                    for m in sorted(poses))
        self.published += 1
        return Outputs(root, grid, encode_occupancy_grid(grid, frame_id="map", stamp=stamp),
                       encode_tf(list(trs)), trs)

    def status(self) -> dict[str, Any]:
        got = self.largest_root()
        return {"fleet": self.fleet, "layout": self.layout.kind, "received": self.received,
                "robots": dict(sorted(self.topics.items())), "published": self.published,
                "malformed": sum(self.malformed.values()), "dropped": dict(self.malformed),
                "root": None if got is None else got[0],
                "merged": [] if got is None else sorted(got[1]),
                "tree_version": None if self.tree is None else self.tree.version}


# -- the process ----------------------------------------------------------------
class _RosOut:
    """One output topic: a latched publisher (advanced publisher cache + a queryable)."""

    def __init__(self, session: Any, key: str, *, rmw: bool) -> None:
        import zenoh
        import zenoh.ext

        self.key, self.rmw = key, rmw
        self.latest: tuple[bytes, bytes | None] | None = None
        self.seq = 0
        self.gid = os.urandom(16)
        self.pub = zenoh.ext.declare_advanced_publisher(
            session, key, congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zenoh.ext.CacheConfig(1), publisher_detection=True)
        self.queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: Any) -> None:
        latest = self.latest
        if latest is not None:
            query.reply(self.key, latest[0], attachment=latest[1])

    def put(self, payload: bytes) -> None:
        self.seq += 1
        att = attachment(self.seq, time.time_ns(), self.gid) if self.rmw else None
        self.latest = (payload, att)
        self.pub.put(payload, attachment=att)


def run(cfg: GatewayConfig, *, stop: threading.Event | None = None) -> int:
    """Run the gateway until SIGINT/SIGTERM, ``stop`` or ``cfg.duration``."""
    try:
        layout = make_layout(cfg.layout, prefix=cfg.bridge_prefix, domain=cfg.domain)
    except ValueError as exc:
        raise NodeUsageError(str(exc)) from None
    stop = stop or stop_on_signals()
    fleet = cfg.zenoh.fleet
    gw = Ros2Gateway(fleet, layout)
    ros_box, fleet_box = Mailbox(), Mailbox()
    try:
        conf = zenoh_config(cfg.zenoh)
        # the advanced publishers' cache (latching) orders samples by timestamp
        conf.insert_json5("timestamping/enabled", "true")
        with open_session(conf) as session:
            _serve(session, gw, layout, cfg, ros_box, fleet_box, stop)
    finally:
        _write_status(cfg.status, gw)
    log.info("gateway stopped: %d maps in, %d global maps out, %d dropped", gw.received,
             gw.published, sum(gw.malformed.values()))
    return 0


def _serve(session: Any, gw: Ros2Gateway, layout: Layout, cfg: GatewayConfig, ros_box: Mailbox,
           fleet_box: Mailbox, stop: threading.Event) -> None:
    import zenoh.ext

    rmw = layout.kind == "rmw"
    zid = str(session.info.zid())
    fleet = gw.fleet
    keep: list[Any] = [
        session.declare_subscriber(map_key(fleet, "*"), fleet_box.on_sample),
        session.declare_subscriber(tree_key(fleet), fleet_box.on_sample),
        # history: the latched maps of publishers that were there first
        zenoh.ext.declare_advanced_subscriber(
            session, layout.map_selector(), ros_box.on_sample,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True)),
    ]
    outs = {t: _RosOut(session, layout.key(t, typ), rmw=rmw)
            for t, typ in ((MAP_TOPIC, OCCUPANCY_GRID), (TF_TOPIC, TF_MESSAGE))}
    tokens: dict[str, Any] = {}
    if rmw:
        lv = session.liveliness()
        keep += [lv.declare_token(layout.node_token(zid)),
                 lv.declare_token(layout.entity_token(zid, 1, "MP", MAP_TOPIC, OCCUPANCY_GRID,
                                                      QOS_LATCHED)),
                 lv.declare_token(layout.entity_token(zid, 2, "MP", TF_TOPIC, TF_MESSAGE, QOS_TF)),
                 lv.declare_subscriber(layout.graph_selector(), ros_box.on_liveliness, history=True)]
    # what was there before us: the tree, every map, and latched ROS maps behind a queryable
    for sel, box in ((tree_key(fleet), fleet_box), (map_key(fleet, "*"), fleet_box),
                     (layout.map_selector(), ros_box)):
        session.get(sel, box.on_reply, timeout=2.0)
    robots: dict[str, tuple[Any, ...]] = {}
    log.info("ros2 gateway up: layout %s, maps from %s, global map on %s", layout.kind,
             layout.map_selector(), outs[MAP_TOPIC].key)
    start = time.monotonic()
    last_status = -1.0
    while not stop.is_set():
        now = time.monotonic()
        if cfg.duration is not None and now - start >= cfg.duration:
            break
        samples, events = ros_box.take()
        for key, payload in samples:
            got = gw.on_ros_map(key, payload)
            if got is not None:
                _publish_robot(session, gw, robots, tokens, layout, zid, *got)
        for key, what in events:
            topic = layout.publisher_topic(key) if what == "put" else None
            if topic is not None and topic not in tokens:
                tokens[topic] = _subscription_token(session, layout, zid, len(tokens), topic)
        fsamples, _ = fleet_box.take()
        for key, payload in fsamples:
            (gw.on_tree if key == tree_key(fleet) else gw.on_fleet_map)(key, payload)
        out = gw.outputs(time.time())
        if out is not None:
            outs[MAP_TOPIC].put(out.map_cdr)
            outs[TF_TOPIC].put(out.tf_cdr)
            log.info("global map of %s (%d x %d cells, %d robots) published", out.root,
                     out.grid.shape[1], out.grid.shape[0], len(out.transforms))
        if cfg.status is not None and (out is not None or now - last_status > 0.5):
            _write_status(cfg.status, gw)
            last_status = now
        stop.wait(max(0.0, cfg.period - (time.monotonic() - now)))
    del keep, robots, tokens, outs


def _subscription_token(session: Any, layout: Layout, zid: str, n: int, topic: str) -> Any:
    """Our subscription to ``topic`` in rmw_zenoh's graph (``ros2 topic info`` counts it)."""
    return session.liveliness().declare_token(
        layout.entity_token(zid, 10 + n, "MS", topic, OCCUPANCY_GRID, QOS_LATCHED))


def _publish_robot(session: Any, gw: Ros2Gateway, robots: dict[str, tuple[Any, ...]],
                   tokens: dict[str, Any], layout: Layout, zid: str, robot: str,
                   payload: bytes) -> None:
    """Publish a robot's remmerg map; its first map also declares what a robot node does."""
    if robot not in robots:
        key = map_key(gw.fleet, robot)

        def on_query(query: Any, robot: str = robot, key: str = key) -> None:
            latest = gw.ours.get(robot)
            if latest is not None:
                query.reply(key, latest)

        robots[robot] = (publisher(session, key), session.declare_queryable(key, on_query),
                         session.liveliness().declare_token(alive_key(gw.fleet, "robot", robot)))
        topic = gw.topics[robot]
        if layout.kind == "rmw" and topic not in tokens:
            tokens[topic] = _subscription_token(session, layout, zid, len(tokens), topic)
        log.info("robot %s from %s joins fleet %s", robot, topic, gw.fleet)
    robots[robot][0].put(payload)


def _write_status(path: Path | None, gw: Ros2Gateway) -> None:
    if path is not None:
        atomic_write(path, json.dumps(gw.status()).encode())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="remmerg ros2", description=__doc__.split("\n\n")[0],
        epilog="example: remmerg ros2 --layout rmw --domain 0 --connect tcp/127.0.0.1:7447\n"
               "keys, frames and what is not supported: docs/ros2.md",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layout", choices=("bridge", "rmw"), default="bridge",
                   help="zenoh-bridge-ros2dds keys (default) or rmw_zenoh keys and graph tokens")
    p.add_argument("--domain", type=int, default=0, metavar="N",
                   help="ROS_DOMAIN_ID of the rmw layout (default 0)")
    p.add_argument("--bridge-prefix", default="", metavar="P",
                   help="the bridge's namespace prefix: keys P/robot1/map (default none)")
    p.add_argument("--status", type=Path, default=None, metavar="FILE",
                   help="write a JSON status file (robots, dropped messages by reason, ...)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``remmerg ros2``."""
    a = _parser().parse_args(argv)

    def go() -> int:
        if a.duration is not None and not a.duration > 0:
            raise NodeUsageError(f"--duration must be a positive number, got {a.duration}")
        cfg = GatewayConfig(zenoh=zenoh_options(a), layout=a.layout, domain=a.domain,
                            bridge_prefix=a.bridge_prefix, status=a.status, duration=a.duration)
        setup_logging(a.log_level, f"ros2[{a.layout}]")
        return run(cfg)

    return run_cli("remmerg ros2", go)


if __name__ == "__main__":
    sys.exit(main())
