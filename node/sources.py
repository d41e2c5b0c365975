"""Where a robot node's local map comes from: replayed map files, a simulated robot, a Roomba.

A source is stepped by the node's loop with the wall-clock time that passed;
it says whether its map changed, and exposes the map, the robot's pose in its
map frame and, for simulated robots only, the true placement of the map frame
in the world (``map_to_world``, what ``truth.json`` records).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np

from remmerg.errors import MapFormatError
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D

log = logging.getLogger("remmerg.robot")

__all__ = ["MapSource", "ReplaySource", "SimSource", "RoombaSource", "load_world",
           "replay_stages"]


class MapSource(ABC):
    """The interface the robot node drives."""

    #: a robot id the source suggests (file stem, directory name), or None
    name_hint: str | None = None
    #: the map frame's pose in the world (simulation only)
    map_to_world: Rigid2D | None = None

    @abstractmethod
    def advance(self, dt: float) -> bool:
        """Let ``dt`` seconds of wall-clock time pass; True when the map changed."""

    @property
    @abstractmethod
    def grid(self) -> OccupancyGrid | None:
        """The current map (None before the first one)."""

    @property
    def pose(self) -> Rigid2D | None:
        """The robot's pose in its map frame, if known."""
        return None

    @property
    def finished(self) -> bool:
        """True when the map will not change any more (a replay that ended)."""
        return False

    def status(self) -> dict[str, Any]:
        """Source-specific counters for the node's status file (default: none)."""
        return {}

    def close(self) -> None:  # noqa: B027 - optional hook, most sources hold nothing
        """Release hardware; the default has none."""


def replay_stages(paths: list[Path]) -> list[Path]:
    """Expand replay inputs: a YAML is one stage, a directory its YAMLs in name order."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            stages = sorted(p.glob("*.yaml"))
            if not stages:
                raise MapFormatError("directory holds no map YAML files", p)
            out += stages
        elif p.suffix in (".yaml", ".yml"):
            out.append(p)
        else:
            raise MapFormatError("not a map YAML file or a directory of stages", p)
    return out


class ReplaySource(MapSource):
    """Replays map files as a robot's map over time: stage k at ``k * interval`` s.

    All stages are read (and validated) up front, so a bad file stops the node at
    start with one clear line, not in the middle of a run. With ``lazy`` (map files
    only: the many robots of one ``remmerg robot --replay-fleet`` process) only the
    first stage is read up front, and each later one when it is due, so the process
    holds one map per robot: a later file that cannot be read is logged and counted
    (``bad_stages``), and the previous stage stays. ``phase`` (seconds, below
    ``interval``) brings every stage after the first that much earlier, so robots
    replayed side by side do not all publish in the same instant.
    """

    def __init__(self, paths: list[Path], *, interval: float = 2.0,
                 topic: str | None = None, lazy: bool = False, phase: float = 0.0) -> None:
        from remmerg.maps.mapio import read_map
        from remmerg.maps.rosbag import is_bag

        first = Path(paths[0]) if paths else None
        self._paths: list[Path] = []
        self.bad_stages = 0
        if first is not None and is_bag(first):
            self.name_hint, self._grids = _bag_stages(paths, topic)
            self._init(interval, phase)
            return
        stages = replay_stages(paths)
        if not stages:
            raise MapFormatError("no map to replay")
        if lazy:
            self._paths = stages
            self._grids = [read_map(stages[0])]
        else:
            self._grids = [read_map(p) for p in stages]
        self.name_hint = first.name if first.is_dir() else first.stem  # type: ignore[union-attr]
        self._init(interval, phase)

    def _init(self, interval: float, phase: float = 0.0) -> None:
        self.interval = max(0.0, float(interval))
        self.phase = float(phase) % self.interval if self.interval > 0 else 0.0
        self._t = 0.0
        self._k = -1
        self._count = len(self._paths) or len(self._grids)
        self._current: OccupancyGrid | None = None

    def advance(self, dt: float) -> bool:
        self._t += dt
        last = self._count - 1
        due = last if self.interval == 0 else \
            min(last, int((self._t + self.phase) / self.interval))
        if due > self._k:
            self._k = due
            return self._load(due)
        return False

    def _load(self, k: int) -> bool:
        """Make stage ``k`` current; False when a lazily read file fails (kept: the last)."""
        if not self._paths:
            self._current = self._grids[k]
            return True
        first = self._grids.pop() if self._grids else None  # read up front; held once only
        if k == 0 and first is not None:
            self._current = first
            return True
        from remmerg.maps.mapio import read_map

        try:
            self._current = read_map(self._paths[k])
        except (OSError, MapFormatError) as exc:
            self.bad_stages += 1
            log.warning("stage %s not replayed (the previous one stays): %s", self._paths[k], exc)
            return False
        return True

    @property
    def grid(self) -> OccupancyGrid | None:
        return self._current

    @property
    def finished(self) -> bool:
        return self._k == self._count - 1

    def status(self) -> dict[str, Any]:
        return {"bad_stages": self.bad_stages} if self.bad_stages else {}


def _bag_stages(paths: list[Path], topic: str | None) -> tuple[str, list[OccupancyGrid]]:
    """One robot's maps from a ROS bag: the OccupancyGrid topic matching ``topic`` (a regex;
    optional when the bag holds one), its messages in time order."""
    from remmerg.maps.rosbag import read_bag

    if len(paths) != 1:
        raise MapFormatError("replay a bag alone (one --replay BAG)", paths[0])
    robots = read_bag(paths[0], topics=topic)
    if len(robots) != 1:
        raise MapFormatError(f"bag holds {len(robots)} OccupancyGrid topics "
                             f"({', '.join(r.topic for r in robots[:4])}): pick one with --topic",
                             paths[0])
    return robots[0].robot, list(robots[0].stages)


def load_world(spec: str) -> OccupancyGrid:
    """A world grid: a map YAML path, or ``generated[:SEED]`` for generated rooms."""
    from remmerg.robot_side.world import generate_rooms

    if spec.startswith("generated"):
        _, _, seed = spec.partition(":")
        # 2 x 4 furnished rooms: varied enough that robots' partial maps are not
        # ambiguous (a 2 x 3 building of bare rooms is refused by the engine's guard).
        return generate_rooms(int(seed or 0), rows=2, cols=4, boxes=5)
    from remmerg.maps.mapio import read_map

    return read_map(spec)


class SimSource(MapSource):
    """A simulated robot (remmerg.robot_side.sim.SimRobot) exploring a world, faster than real time.

    Robot ``index`` of ``count`` starts at the ``index``-th of the start poses
    drawn with ``fleet_seed``, so N node processes given the same world and seed
    spread like one ``remmerg sim`` fleet.
    """

    def __init__(self, world: str, *, index: int = 0, count: int = 1, fleet_seed: int = 0,
                 speed: float = 4.0, step: float = 0.05, sensor: str = "range",
                 spread: float | None = None) -> None:
        from remmerg.robot_side.sim import SimRobot
        from remmerg.robot_side.world import World, start_poses

        if not 0 <= index < count:
            raise ValueError(f"robot index {index} outside 0..{count - 1}")
        grid = load_world(world)
        self.world = World.from_grid(grid)
        starts = start_poses(self.world, count, np.random.default_rng(fleet_seed), spread=spread)
        self.robot = SimRobot(self.world, starts[index], seed=fleet_seed * 1000 + index + 1,
                              sensor=sensor)
        self.map_to_world = self.robot.map_to_world
        self.speed, self.step = float(speed), float(step)
        self._debt = 0.0

    def advance(self, dt: float) -> bool:
        self._debt = min(self._debt + dt * self.speed, 20 * self.step)  # never spiral
        n = int(self._debt / self.step)
        for _ in range(n):
            self.robot.step(self.step)
        self._debt -= n * self.step
        return n > 0

    @property
    def grid(self) -> OccupancyGrid | None:
        return self.robot.map

    @property
    def pose(self) -> Rigid2D | None:
        return self.robot.pose


class RoombaSource(MapSource):
    """A real (or emulated) Roomba over serial: its bumps and footprint build the map.

    Drives with the simulator's Roomba-like explorer; odometry from the wheel
    encoders (remmerg.node.roomba); mapping with the thesis's Bayes filter. With
    a ``localizer`` (:class:`remmerg.node.camera.GlyphLocalizer`: upward camera
    plus glyph map) the pose mapped with is odometry fused with glyph fixes,
    in the odometry frame; without one it is odometry alone. ``roomba`` is an
    already open driver (tests), instead of opening ``url``.
    """

    def __init__(self, url: str, *, config: Any = None, resolution: float = 0.1,
                 seed: int = 0, drive: bool = True, localizer: Any = None,
                 roomba: Any = None) -> None:
        from remmerg.robot_side.explorer import Explorer, ExplorerParams
        from remmerg.robot_side.mapping import FilterParams, Mapper
        from remmerg.robot_side.sim import RobotGeometry

        from .roomba import Roomba

        self.localizer = localizer
        try:
            self.roomba = roomba if roomba is not None else \
                Roomba.open(url, **({"config": config} if config else {}))
            self.roomba.start()
        except BaseException:
            if localizer is not None:
                localizer.close()
            raise
        cfg = self.roomba.config
        geometry = RobotGeometry()
        self.geometry = geometry
        self.explorer = Explorer(geometry, ExplorerParams(), np.random.default_rng(seed))
        self.mapper = Mapper(resolution, FilterParams(), footprint_radius=cfg.footprint_radius_m)
        self.drive = drive
        self.timeouts = 0
        self._t = 0.0
        self._pose: Rigid2D = self.roomba.pose

    def advance(self, dt: float) -> bool:
        from .roomba import RoombaTimeout

        try:
            frames = self.roomba.poll(timeout=min(max(dt, 0.0), 0.05))
        except RoombaTimeout as exc:  # silent for a while (busy host, robot asleep): retry
            self.timeouts += 1
            if self.timeouts <= 3 or self.timeouts % 100 == 0:
                log.warning("%s (#%d); still polling", exc, self.timeouts)
            self.roomba.resume_stream()
            return False
        bump = None
        # poll() integrated every frame already, so one pose serves the whole batch
        if self.localizer is not None and any(f.wheel_drop for f in frames):
            self.localizer.relocalize()   # lifted: believe the glyphs wherever it is put down
        p = self._pose = self.roomba.pose if self.localizer is None else \
            self.localizer.update(self.roomba.pose)
        if self.localizer is not None:
            self.map_to_world = self.localizer.map_to_world
        for f in frames:
            self.mapper.update_footprint(p.x, p.y)
            bearing = self.roomba.config.contact_bearing(f.bump_left, f.bump_right)
            if bearing is not None:
                bump = bearing
                self.mapper.update_bumps(p.x, p.y, p.yaw, [bearing])
        self._t += dt
        if self.drive:
            vl, vr = self.explorer.command(self._t, max(dt, 1e-3), bump)
            self.roomba.drive_direct(1000.0 * vl, 1000.0 * vr)
        return bool(frames)

    @property
    def grid(self) -> OccupancyGrid | None:
        return self.mapper.grid()

    @property
    def pose(self) -> Rigid2D | None:
        return self.roomba.pose if self.localizer is None else self._pose

    def status(self) -> dict[str, Any]:
        return {} if self.localizer is None else {"glyphs": self.localizer.stats()}

    def close(self) -> None:
        try:
            self.roomba.close()
        finally:
            if self.localizer is not None:
                self.localizer.close()

