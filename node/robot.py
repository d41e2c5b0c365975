"""``remmerg robot``: a robot node that maps and publishes its local map over Zenoh.

The node runs a map source (replayed map files, a simulated robot, or a Roomba
on a serial port), and

* publishes its map on ``remmerg/FLEET/map/ROBOT`` when it changed, at most at
  ``--rate`` Hz, with a per-robot version that keeps growing across restarts
  (persisted in ``--state-dir``, else milliseconds of wall-clock time);
* answers queries on the same key with its latest map (late joiners, a merger
  that restarts);
* declares the liveliness token ``remmerg/FLEET/alive/robot/ROBOT``;
* listens on its own key: malformed messages there are counted and logged, and
  a valid map from another process with the same id is reported (two robots
  configured with one id would corrupt each other's map).

``--replay-fleet DIR`` replays every robot of a ``remmerg dataset`` / ``remmerg sim``
directory (``DIR/ROBOT/stage_KK.yaml``; ``--robots N``: the first N) in this one
process: one Zenoh session, and for each robot what a node of its own does - its
key, version, publications, queryable, liveliness token and own-key check - so a
merger cannot tell it from N processes. Stages are read when due (one map per
robot held) and each robot's are shifted by a fraction of ``--interval``, so the
fleet's publications spread over the interval. It costs a machine far less than
N processes (the fleet benchmark's many robots: ``tools/bench service
--robots-from replay``).

SIGINT / SIGTERM stop it cleanly (the session is closed, the token withdrawn).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from remmerg.codec.keys import alive_key, map_key
from remmerg.codec.wire import decode_map, encode_map
from remmerg.errors import WireFormatError

from .common import NodeUsageError, chunk_arg, run_cli, setup_logging, stop_on_signals
from .persist import VersionCounter, atomic_write
from .session import (
    Mailbox,
    ZenohOptions,
    add_zenoh_args,
    open_session,
    publisher,
    zenoh_config,
    zenoh_options,
)
from .sources import MapSource, ReplaySource, RoombaSource, SimSource

__all__ = ["RobotNodeConfig", "RobotNode", "make_source", "run", "main"]

log = logging.getLogger("remmerg.robot")


@dataclass
class RobotNodeConfig:
    """Everything a robot node needs (``main`` builds it from the command line)."""

    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    robot: str | None = None
    source: str = "replay"
    replay: list[Path] = field(default_factory=list)
    topic: str | None = None
    interval: float = 2.0
    world: str = "generated"
    index: int = 0
    count: int = 1
    fleet_seed: int = 0
    speed: float = 4.0
    sensor: str = "range"
    spread: float | None = None
    serial: str | None = None
    robot_config: Path | None = None
    camera: str | None = None
    glyphs: Path | None = None
    camera_fps: float | None = None
    ceiling_height: float | None = None
    rate: float = 1.0
    state_dir: Path | None = None
    status: Path | None = None
    duration: float | None = None
    lossless: bool = False
    replay_fleet: Path | None = None
    #: with ``replay_fleet``: how many of its robots (None: all)
    replay_count: int | None = None


def make_source(cfg: RobotNodeConfig) -> MapSource:
    """The map source named by ``cfg.source``."""
    if cfg.source != "roomba" and (cfg.camera or cfg.glyphs):
        raise NodeUsageError("--camera and --glyphs localize a Roomba: use them with --source roomba")
    if cfg.source == "replay":
        if not cfg.replay:
            raise NodeUsageError("--source replay needs --replay MAP.yaml or a stage directory")
        return ReplaySource(cfg.replay, interval=cfg.interval, topic=cfg.topic)
    if cfg.source == "sim":
        return SimSource(cfg.world, index=cfg.index, count=cfg.count, fleet_seed=cfg.fleet_seed,
                         speed=cfg.speed, sensor=cfg.sensor, spread=cfg.spread)
    if cfg.source == "roomba":
        if not cfg.serial:
            raise NodeUsageError("--source roomba needs --serial PORT (a device or pyserial URL)")
        return _roomba_source(cfg)
    raise NodeUsageError(f"unknown source {cfg.source!r}")


def _roomba_source(cfg: RobotNodeConfig) -> RoombaSource:
    """A Roomba source, with glyph localization when ``--camera`` and ``--glyphs`` are given."""
    from .robot_config import RobotConfig

    if (cfg.camera is None) != (cfg.glyphs is None):
        raise NodeUsageError("--camera and --glyphs go together (frames and the glyph map they show)")
    robot_cfg = RobotConfig.from_file(cfg.robot_config) if cfg.robot_config else None
    localizer = None
    if cfg.camera is not None and cfg.glyphs is not None:
        from .camera import make_localizer

        localizer = make_localizer(cfg.camera, cfg.glyphs, robot_cfg, fps=cfg.camera_fps,
                                   ceiling_height_m=cfg.ceiling_height)
    return RoombaSource(cfg.serial or "", config=robot_cfg, seed=cfg.fleet_seed, localizer=localizer)


class RobotNode:
    """The robot node's logic, free of Zenoh (tests drive it in-process).

    ``tick(dt, now)`` advances the source and returns the payload to publish, if
    any; ``on_own_key(payload)`` checks what arrives on the node's key.
    """

    def __init__(self, robot: str, fleet: str, source: MapSource, versions: VersionCounter, *,
                 rate: float = 1.0, lossless: bool = False) -> None:
        self.robot, self.fleet, self.source, self.versions = robot, fleet, source, versions
        self.min_period = 1.0 / rate if rate > 0 else 0.0
        self.lossless = lossless
        self.latest: bytes | None = None  # read by the queryable thread: replaced, never mutated
        self.version: int | None = None
        self.published = 0
        self.malformed = 0
        self.duplicates = 0
        self.bytes_sent = 0
        self.queries = 0
        self._issued: deque[int] = deque(maxlen=64)
        self._dirty = False
        self._digest = b""
        self._last_pub = -1e18

    def tick(self, dt: float, now: float) -> bytes | None:
        """Advance the source by ``dt``; the payload to publish now, or None."""
        if self.source.advance(dt):
            self._dirty = True
        if not self._dirty or now - self._last_pub < self.min_period:
            return None
        grid = self.source.grid
        if grid is None:
            return None
        self._dirty = False
        digest = _digest(grid, self.source.pose)
        if digest == self._digest:  # same cells and pose as last time: nothing to say
            return None
        self._digest = digest
        version = self.versions.next()
        payload = encode_map(self.robot, version, grid, fleet=self.fleet, pose=self.source.pose,
                             stamp=time.time(), lossless=self.lossless)
        self.latest, self.version = payload, version
        self._issued.append(version)
        self._last_pub = now
        self.published += 1
        self.bytes_sent += len(payload)
        return payload

    def on_own_key(self, key: str, payload: bytes) -> None:
        """Validate a message seen on this robot's key (our own puts come back too)."""
        try:
            msg = decode_map(payload)
        except WireFormatError as exc:
            self.malformed += 1
            if self.malformed <= 10 or self.malformed % 100 == 0:
                log.warning("malformed message #%d on %s dropped: %s", self.malformed, key, exc)
            return
        if msg.robot != self.robot or msg.version not in self._issued:
            self.duplicates += 1
            log.error("another process publishes as robot %r on %s (version %d): two robots "
                      "share one id?", msg.robot, key, msg.version)

    def status(self) -> dict[str, Any]:
        """What the node reports in its status file."""
        mw = self.source.map_to_world
        pose = self.source.pose
        return {"robot": self.robot, "fleet": self.fleet, "version": self.version,
                "published": self.published, "bytes_sent": self.bytes_sent,
                "malformed": self.malformed, "duplicates": self.duplicates,
                "queries": self.queries, "finished": self.source.finished,
                "map_to_world": None if mw is None else {"x": mw.x, "y": mw.y, "yaw": mw.yaw},
                "pose": None if pose is None else {"x": pose.x, "y": pose.y, "yaw": pose.yaw},
                **({"source": extra} if (extra := self.source.status()) else {})}


def _digest(grid: Any, pose: Any) -> bytes:
    h = hashlib.blake2b(grid.logodds.tobytes(), digest_size=16)
    h.update(repr((grid.shape, grid.resolution, grid.origin, pose)).encode())
    return h.digest()


def fleet_sources(directory: Path, count: int | None, interval: float) -> list[tuple[str, MapSource]]:
    """The robots of a fleet directory (``DIR/ROBOT/stage_*.yaml``, robot ids in name
    order; the first ``count`` of them), each a lazily read replay whose stages are
    shifted by ``i / n`` of the interval."""
    if not directory.is_dir():
        raise NodeUsageError(f"--replay-fleet {directory}: not a directory")
    robots = sorted(d for d in directory.iterdir()
                    if d.is_dir() and d.name != "final" and any(d.glob("stage_*.yaml")))
    if not robots:
        raise NodeUsageError(f"--replay-fleet {directory}: no ROBOT/stage_*.yaml inside "
                             "(the layout of remmerg dataset / remmerg sim)")
    if count is not None:
        if count > len(robots):
            raise NodeUsageError(f"--robots {count}: {directory} holds {len(robots)} robots")
        robots = robots[:count]
    n = len(robots)
    return [(chunk_arg(d.name, "robot id"),
             ReplaySource(sorted(d.glob("stage_*.yaml")), interval=interval, lazy=True,
                          phase=interval * i / n))
            for i, d in enumerate(robots)]


def run(cfg: RobotNodeConfig, *, stop: threading.Event | None = None) -> int:
    """Run a robot node until SIGINT/SIGTERM, ``stop`` or ``cfg.duration``."""
    if cfg.replay_fleet is not None:
        return run_many(cfg, stop=stop)
    source = make_source(cfg)  # bad inputs fail here, before any signal handler or session
    stop = stop or stop_on_signals()
    robot = chunk_arg(cfg.robot or source.name_hint or "robot", "robot id")
    fleet = cfg.zenoh.fleet
    counter = VersionCounter(None if cfg.state_dir is None else
                             cfg.state_dir / f"{fleet}.{robot}.version")
    node = RobotNode(robot, fleet, source, counter, rate=cfg.rate, lossless=cfg.lossless)
    key = map_key(fleet, robot)
    box = Mailbox()
    try:
        with open_session(zenoh_config(cfg.zenoh)) as session:
            pub = publisher(session, key)

            def on_query(query: Any) -> None:
                node.queries += 1
                if node.latest is not None:
                    query.reply(key, node.latest)

            # Keep every declared entity referenced: a dropped token is withdrawn at once.
            keep = [session.declare_queryable(key, on_query),
                    session.declare_subscriber(key, box.on_sample),
                    session.liveliness().declare_token(alive_key(fleet, "robot", robot))]
            log.info("robot %s up on %s (source %s)", robot, key, cfg.source)
            _loop([(node, pub)], box, cfg, stop, lambda: _write_status(cfg.status, node))
            del keep
    finally:
        source.close()
        _write_status(cfg.status, node)
    log.info("robot %s stopped after %d maps (last version %s)", robot, node.published, node.version)
    return 0


def run_many(cfg: RobotNodeConfig, *, stop: threading.Event | None = None) -> int:
    """Replay every robot of ``cfg.replay_fleet`` in this process, on one session."""
    assert cfg.replay_fleet is not None
    sources = fleet_sources(cfg.replay_fleet, cfg.replay_count, cfg.interval)
    stop = stop or stop_on_signals()
    fleet = cfg.zenoh.fleet
    nodes = [RobotNode(robot, fleet, src, VersionCounter(
                 None if cfg.state_dir is None else cfg.state_dir / f"{fleet}.{robot}.version"),
                 rate=cfg.rate, lossless=cfg.lossless) for robot, src in sources]
    box = Mailbox(limit=max(1000, 20 * len(nodes)))
    try:
        with open_session(zenoh_config(cfg.zenoh)) as session:
            pubs, keep = [], []
            for node in nodes:
                key = map_key(fleet, node.robot)
                pubs.append(publisher(session, key))
                # Keep every declared entity referenced: a dropped token is withdrawn at once.
                keep += [session.declare_queryable(key, _answer(node, key)),
                         session.declare_subscriber(key, box.on_sample),
                         session.liveliness().declare_token(alive_key(fleet, "robot", node.robot))]
            log.info("%d replayed robots up on %s (%s)", len(nodes), map_key(fleet), cfg.replay_fleet)
            _loop(list(zip(nodes, pubs, strict=True)), box, cfg, stop,
                  lambda: _write_many_status(cfg.status, nodes))
            del keep
    finally:
        _write_many_status(cfg.status, nodes)
    log.info("%d replayed robots stopped after %d maps", len(nodes), sum(n.published for n in nodes))
    return 0


def _answer(node: RobotNode, key: str) -> Any:
    def on_query(query: Any) -> None:
        node.queries += 1
        if node.latest is not None:
            query.reply(key, node.latest)
    return on_query


def _loop(nodes: list[tuple[RobotNode, Any]], box: Mailbox, cfg: RobotNodeConfig,
          stop: threading.Event, write_status: Any) -> None:
    tick = min(0.05, min(n.min_period for n, _ in nodes) or 0.05)
    by_key = {map_key(n.fleet, n.robot): n for n, _ in nodes}
    start = last = time.monotonic()
    last_status = -1.0
    while not stop.is_set():
        now = time.monotonic()
        if cfg.duration is not None and now - start >= cfg.duration:
            break
        sent = False
        for node, pub in nodes:
            payload = node.tick(now - last, now)
            if payload is not None:
                pub.put(payload)
                sent = True
                log.debug("published %s version %d (%d bytes)", node.robot, node.version, len(payload))
        last = now
        for k, p in box.take()[0]:
            if (own := by_key.get(k)) is not None:
                own.on_own_key(k, p)
        if cfg.status is not None and ((sent and len(nodes) == 1) or now - last_status > 1.0):
            write_status()
            last_status = now
        stop.wait(max(0.0, tick - (time.monotonic() - now)))


def _write_status(path: Path | None, node: RobotNode) -> None:
    if path is not None:
        atomic_write(path, json.dumps(node.status()).encode())


def _write_many_status(path: Path | None, nodes: list[RobotNode]) -> None:
    """The replayed fleet's status: totals, and each robot's own status."""
    if path is not None:
        doc = {"robots": [n.status() for n in nodes],
               **{k: sum(int(n.status()[k]) for n in nodes)
                  for k in ("published", "bytes_sent", "malformed", "duplicates", "queries")},
               "finished": all(n.source.finished for n in nodes)}
        atomic_write(path, json.dumps(doc).encode())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="remmerg robot", description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", "--id", dest="robot", default=None,
                   help="robot id (default: the replayed file/directory name, or 'robot')")
    p.add_argument("--source", choices=("replay", "sim", "roomba"), default=None,
                   help="map source (default: replay if --replay is given, else sim)")
    p.add_argument("--replay", action="append", type=Path, default=[], metavar="PATH",
                   help="map YAML (one stage) or directory of stages; repeatable, in order; "
                        "or a ROS bag (one robot's OccupancyGrid topic, see --topic)")
    p.add_argument("--topic", default=None, metavar="REGEX",
                   help="replaying a ROS bag: its OccupancyGrid topic to replay (default: the only one)")
    p.add_argument("--replay-fleet", type=Path, default=None, metavar="DIR",
                   help="replay every robot of a remmerg dataset / sim directory "
                        "(DIR/ROBOT/stage_KK.yaml) in this one process, each on its own key "
                        "(--robots N: the first N)")
    p.add_argument("--interval", type=float, default=2.0, help="seconds between replayed stages")
    p.add_argument("--world", default="generated",
                   help="simulated world: map YAML or generated[:SEED] (default: generated)")
    p.add_argument("--index", type=int, default=0, help="this robot's index in the simulated fleet")
    p.add_argument("--robots", dest="count", type=int, default=None,
                   help="simulated fleet size (default 1); with --replay-fleet, how many of its "
                        "robots (default all)")
    p.add_argument("--seed", dest="fleet_seed", type=int, default=0, help="simulated fleet seed")
    p.add_argument("--speed", type=float, default=4.0, help="simulated seconds per wall second")
    p.add_argument("--sensor", choices=("range", "bump"), default="range")
    p.add_argument("--spread", type=float, default=None,
                   help="simulated starts within this many metres of one point")
    p.add_argument("--serial", default=None, help="Roomba serial device or pyserial URL")
    p.add_argument("--robot-config", type=Path, default=None, metavar="FILE",
                   help="Roomba geometry and camera intrinsics, JSON/YAML (default: Roomba 560)")
    p.add_argument("--camera", default=None, metavar="SPEC",
                   help="upward camera for glyph localization (roomba): a device index, "
                        "a video file or a directory of images; needs --glyphs")
    p.add_argument("--glyphs", type=Path, default=None, metavar="FILE",
                   help="glyph map YAML/JSON: marker id -> ceiling position, yaw, size")
    p.add_argument("--camera-fps", type=float, default=None, metavar="FPS",
                   help="replay rate of a --camera directory (default 10) or video (its own)")
    p.add_argument("--ceiling-height", type=float, default=None, metavar="M",
                   help="ceiling above the floor (m); overrides the robot config's")
    p.add_argument("--rate", type=float, default=1.0, help="max map publications per second")
    p.add_argument("--state-dir", type=Path, default=None,
                   help="directory keeping the map version across restarts")
    p.add_argument("--status", type=Path, default=None, help="write a JSON status file here")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--lossless", action="store_true", help="send float32 cells (no quantisation)")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def _check_numbers(a: argparse.Namespace) -> None:
    positive = {"--speed": a.speed, "--rate": a.rate, "--interval": a.interval}
    if a.duration is not None:
        positive["--duration"] = a.duration
    for flag, v in positive.items():
        if not (math.isfinite(v) and v > 0):
            raise NodeUsageError(f"{flag} must be a positive number, got {v}")
    for flag, v in (("--camera-fps", a.camera_fps), ("--ceiling-height", a.ceiling_height)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise NodeUsageError(f"{flag} must be a positive number, got {v}")
    if a.spread is not None and not (math.isfinite(a.spread) and a.spread > 0):
        raise NodeUsageError(f"--spread must be a positive number of metres, got {a.spread}")
    if a.world and a.world.startswith("generated"):
        seed = a.world.partition(":")[2]
        if seed and not seed.isdigit():
            raise NodeUsageError(f"--world {a.world!r}: expected generated or generated:SEED (an integer)")


def _check_replay_fleet(a: argparse.Namespace) -> None:
    if a.replay_fleet is None:
        return
    if a.replay or a.robot or a.source not in (None, "replay"):
        raise NodeUsageError("--replay-fleet replays a whole fleet: no --replay, --robot or "
                             "--source sim/roomba with it")
    if a.count is not None and a.count < 1:
        raise NodeUsageError(f"--robots must be at least 1, got {a.count}")


def config_from_args(a: argparse.Namespace) -> RobotNodeConfig:
    """The node config of parsed flags."""
    _check_numbers(a)
    _check_replay_fleet(a)
    return RobotNodeConfig(
        zenoh=zenoh_options(a), robot=a.robot, source=a.source or ("replay" if a.replay or a.replay_fleet else "sim"),
        replay=a.replay, topic=a.topic, interval=a.interval, world=a.world, index=a.index,
        count=1 if a.count is None else a.count, replay_fleet=a.replay_fleet, replay_count=a.count,
        fleet_seed=a.fleet_seed, speed=a.speed, sensor=a.sensor, spread=a.spread, serial=a.serial,
        robot_config=a.robot_config, camera=a.camera, glyphs=a.glyphs, camera_fps=a.camera_fps,
        ceiling_height=a.ceiling_height, rate=a.rate, state_dir=a.state_dir, status=a.status, duration=a.duration,
        lossless=a.lossless)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``remmerg robot``."""
    a = _parser().parse_args(argv)

    def go() -> int:
        cfg = config_from_args(a)
        name = cfg.robot or (cfg.replay[0].stem if cfg.replay else
                             "fleet" if cfg.replay_fleet else f"sim{cfg.index}")
        setup_logging(a.log_level, f"robot[{name}]")
        return run(cfg)

    return run_cli("remmerg robot", go)


if __name__ == "__main__":
    sys.exit(main())
