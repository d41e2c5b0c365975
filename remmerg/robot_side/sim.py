"""A fleet simulator, pure and stepped by the caller: robots, sensors, mapping.

The robots drive in a :class:`~remmerg.robot_side.world.World` (walls, clearance,
ray casting, start poses, generated buildings: :mod:`remmerg.robot_side.world`).
Pieces (each usable alone; the robot node and the Roomba emulator use them)::

    body = DiffDrive(Rigid2D(x, y, yaw))   # true pose in the world frame
    contact = body.step(v_left, v_right, dt, world)  # -> bump bearing or None
    body.last_travel                       # (left, right) wheel travel of the step

    robot = SimRobot(world, start, seed=1, sensor="bump" | "range")
    robot.step(dt)          # explore (remmerg.robot_side.explorer), sense, update odometry and map
    robot.pose              # estimated pose in the robot's map frame
    robot.true_pose         # true pose in the world frame
    robot.map               # OccupancyGrid, in the robot's map frame
    robot.map_to_world      # p_world = map_to_world.apply(p_map)

Frames: the world frame is the one of the world grid (its YAML origin). A robot's
map frame is its odometry frame: its start pose is ``map_frame`` (identity by
default, i.e. the start pose is the origin); pass a random ``map_frame`` to store a
map under an arbitrary rigid transform without resampling it.

Motion is a disc robot with differential drive (Roomba 560 geometry by default);
a step that would bring the disc into a wall is cancelled (the wheels stall, so
odometry sees no travel) and reports a bump if the contact is in front (the
bumper covers the front half, split into a left and a right switch as on a
Roomba). Odometry integrates noisy wheel travel (a per-wheel scale error drawn
once, a wheel-base error, and random noise growing with the square root of the
distance); glyph fixes (thesis 4.1.1) reset the estimate to the truth plus small
noise every ``glyph_interval`` seconds (default 5 s; None: free drift).
Robots do not see each other. Everything random comes from ``numpy.random.Generator(seed)``: same seed, same run.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D, wrap_angle
from .explorer import Explorer, ExplorerParams
from .mapping import FilterParams, Mapper
from .world import World

__all__ = [
    "RobotGeometry",
    "DiffDrive",
    "OdometryNoise",
    "Odometry",
    "RangeSensor",
    "SimRobot",
]


# --------------------------------------------------------------------------- robot body
@dataclass(frozen=True, slots=True)
class RobotGeometry:
    """Disc robot with differential drive; defaults of an iRobot Roomba 560 (metres)."""

    radius: float = 0.17
    wheel_base: float = 0.235
    #: Bearing (rad) at which a left-only / right-only bump is mapped.
    bumper_bearing: float = 0.7
    #: Contacts within this bearing of straight ahead press both switches.
    bumper_both: float = 0.35


class DiffDrive:
    """True state of a differential-drive disc robot in the world frame."""

    def __init__(self, pose: Rigid2D, geometry: RobotGeometry | None = None) -> None:
        self.x, self.y, self.yaw = pose.x, pose.y, pose.yaw
        self.geometry = geometry or RobotGeometry()
        self.last_travel = (0.0, 0.0)

    @property
    def pose(self) -> Rigid2D:
        return Rigid2D(self.x, self.y, self.yaw)

    def step(self, v_left: float, v_right: float, dt: float, world: World | None = None) -> float | None:
        """Drive the wheels at (v_left, v_right) m/s for ``dt`` seconds.

        Returns the bump bearing (rad, robot frame, 0 ahead, positive left) when the
        move was blocked by a wall in front; the robot then stays where it was and
        ``last_travel`` is (0, 0). A move blocked from behind is cancelled silently.
        """
        g = self.geometry
        dl, dr = v_left * dt, v_right * dt
        d = 0.5 * (dl + dr)
        dth = (dr - dl) / g.wheel_base
        mid = self.yaw + 0.5 * dth
        nx, ny = self.x + d * math.cos(mid), self.y + d * math.sin(mid)
        if world is not None and d != 0.0:
            new_c = world.clearance(nx, ny)
            if new_c < g.radius and new_c < world.clearance(self.x, self.y) + 1e-9:
                self.last_travel = (0.0, 0.0)
                wx, wy = world.nearest_wall(nx, ny)
                bearing = wrap_angle(math.atan2(wy - self.y, wx - self.x) - self.yaw)
                return bearing if abs(bearing) <= 0.5 * math.pi else None
        self.x, self.y, self.yaw = nx, ny, wrap_angle(self.yaw + dth)
        self.last_travel = (dl, dr)
        return None


@dataclass(frozen=True, slots=True)
class OdometryNoise:
    """Odometry error model (all zero: perfect odometry).

    scale_sigma: std of each wheel's scale error (drawn once per robot, fraction).
    base_sigma: std of the wheel-base error (drawn once, fraction).
    wheel_sigma: random wheel travel noise, metres per sqrt(metre) travelled.
    glyph_interval: seconds between absolute (glyph) fixes; None for none. The
    default (5 s) models the thesis's ceiling glyphs seen now and then; without
    fixes the default wheel errors (0.1 %) drift about 0.5 m and 9 degrees in 2
    minutes of Roomba-like driving (its in-place turns dominate).
    glyph_sigma: (metres, radians) std of a fix.
    """

    scale_sigma: float = 0.001
    base_sigma: float = 0.001
    wheel_sigma: float = 0.001
    glyph_interval: float | None = 5.0
    glyph_sigma: tuple[float, float] = (0.01, math.radians(0.5))

    @classmethod
    def perfect(cls) -> OdometryNoise:
        return cls(0.0, 0.0, 0.0, None, (0.0, 0.0))


class Odometry:
    """The robot's estimated pose, integrated from measured wheel travel."""

    def __init__(self, start: Rigid2D, geometry: RobotGeometry, noise: OdometryNoise,
                 rng: np.random.Generator) -> None:
        self.x, self.y, self.yaw = start.x, start.y, start.yaw
        self.noise = noise
        self.rng = rng
        self._kl = 1.0 + noise.scale_sigma * float(rng.standard_normal())
        self._kr = 1.0 + noise.scale_sigma * float(rng.standard_normal())
        self._base = geometry.wheel_base * (1.0 + noise.base_sigma * float(rng.standard_normal()))

    @property
    def pose(self) -> Rigid2D:
        return Rigid2D(self.x, self.y, self.yaw)

    def update(self, dl: float, dr: float) -> None:
        """Integrate one step of true wheel travel (metres) as the encoders see it."""
        if dl == 0.0 and dr == 0.0:
            return
        n = self.noise
        ml, mr = dl * self._kl, dr * self._kr
        if n.wheel_sigma > 0.0:
            e = self.rng.standard_normal(2)
            ml += n.wheel_sigma * math.sqrt(abs(dl)) * float(e[0])
            mr += n.wheel_sigma * math.sqrt(abs(dr)) * float(e[1])
        d = 0.5 * (ml + mr)
        dth = (mr - ml) / self._base
        mid = self.yaw + 0.5 * dth
        self.x += d * math.cos(mid)
        self.y += d * math.sin(mid)
        self.yaw = wrap_angle(self.yaw + dth)

    def fix(self, pose: Rigid2D) -> None:
        """Absolute fix (a glyph sighting): the pose in this frame, plus fix noise."""
        sp, sa = self.noise.glyph_sigma
        e = self.rng.standard_normal(3)
        self.x = pose.x + sp * float(e[0])
        self.y = pose.y + sp * float(e[1])
        self.yaw = wrap_angle(pose.yaw + sa * float(e[2]))


# --------------------------------------------------------------------------- sensors
@dataclass(frozen=True, slots=True)
class RangeSensor:
    """A short lidar-like range sensor: ``beams`` rays over ``fov`` radians, centred ahead."""

    max_range: float = 3.0
    beams: int = 180
    fov: float = 2.0 * math.pi
    rate: float = 5.0
    sigma: float = 0.01

    def angles(self) -> NDArray[np.float64]:
        """Beam bearings in the robot frame (do not modify the returned array)."""
        return _beam_angles(self.beams, self.fov)

    def scan(self, world: World, x: float, y: float, yaw: float,
             rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(bearings in the robot frame, ranges) seen from the true pose; inf = no return."""
        a = self.angles()
        r = world.raycast(x, y, a + yaw, self.max_range)
        if self.sigma > 0:
            r = r + self.sigma * rng.standard_normal(r.shape)
        return a, r


@functools.lru_cache(maxsize=32)
def _beam_angles(beams: int, fov: float) -> NDArray[np.float64]:
    if fov >= 2.0 * math.pi - 1e-9:
        a = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    else:
        a = np.linspace(-0.5 * fov, 0.5 * fov, beams)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------- the robot
class SimRobot:
    """A simulated robot: body, explorer, sensors, odometry and its own Mapper.

    Parameters
    ----------
    world
        The world it drives in.
    start
        True start pose in the world frame.
    seed
        Seeds everything random about this robot.
    sensor
        ``"bump"`` (thesis: bumper and footprint only) or ``"range"`` (plus a short
        range sensor, see :class:`RangeSensor`).
    resolution
        Map cell size in metres (thesis: 0.1).
    rate
        Default step rate in Hz (thesis: 50); ``step(dt)`` may use any ``dt``.
    map_frame
        The start pose expressed in the map frame (identity: start = origin).
    """

    def __init__(self, world: World, start: Rigid2D, *, seed: int = 0, sensor: str = "bump",
                 resolution: float = 0.1, rate: float = 50.0,
                 geometry: RobotGeometry | None = None, noise: OdometryNoise | None = None,
                 range_sensor: RangeSensor | None = None, explorer: ExplorerParams | None = None,
                 filter_params: FilterParams | None = None,
                 map_frame: Rigid2D | None = None) -> None:
        if sensor not in ("bump", "range"):
            raise ValueError(f"sensor must be 'bump' or 'range', got {sensor!r}")
        self.world = world
        self.geometry = geometry or RobotGeometry()
        self.rng = np.random.default_rng(seed)
        self.sensor = sensor
        self.rate = float(rate)
        self.range_sensor = range_sensor or RangeSensor()
        self.body = DiffDrive(start, self.geometry)
        frame = map_frame or Rigid2D.identity()
        #: p_world = map_to_world.apply(p_map)
        self.map_to_world = start @ frame.inverse()
        self._world_to_map = self.map_to_world.inverse()
        self.odometry = Odometry(frame, self.geometry, noise or OdometryNoise(), self.rng)
        self.explorer = Explorer(self.geometry, explorer or ExplorerParams(), self.rng)
        params = (filter_params or FilterParams()).at_rate(self.rate)
        self.mapper = Mapper(resolution, params, footprint_radius=self.geometry.radius)
        self.time = 0.0
        self.bumps = 0
        self._bump: float | None = None
        self._next_scan = 0.0
        gi = self.odometry.noise.glyph_interval
        self._next_fix = gi if gi else math.inf
        self._params_at: dict[float, FilterParams] = {self.rate: params}

    @property
    def pose(self) -> Rigid2D:
        """Estimated pose in the map frame (what the robot believes)."""
        return self.odometry.pose

    @property
    def true_pose(self) -> Rigid2D:
        """True pose in the world frame."""
        return self.body.pose

    @property
    def map(self) -> OccupancyGrid:
        """The robot's current map, in its map frame."""
        return self.mapper.grid()

    def _mapped_bearing(self, bearing: float) -> float:
        g = self.geometry
        if abs(bearing) <= g.bumper_both:
            return 0.0
        return math.copysign(g.bumper_bearing, bearing)

    def step(self, dt: float | None = None) -> None:
        """Advance the robot by ``dt`` seconds (default ``1 / rate``)."""
        dt = 1.0 / self.rate if dt is None else float(dt)
        vl, vr = self.explorer.command(self.time, dt, self._bump)
        self._bump = self.body.step(vl, vr, dt, self.world)
        self.odometry.update(*self.body.last_travel)
        self.time += dt
        if self.time >= self._next_fix:
            self.odometry.fix(self._world_to_map @ self.body.pose)
            self._next_fix = max(self._next_fix + (self.odometry.noise.glyph_interval or math.inf),
                                 self.time)
        od = self.odometry
        rate = round(1.0 / dt, 6)
        params = self._params_at.get(rate) or self._params_at.setdefault(
            rate, self.mapper.params.at_rate(rate))
        self.mapper.update_footprint(od.x, od.y, params)
        if self._bump is not None:
            self.bumps += 1
            self.mapper.update_bumps(od.x, od.y, od.yaw, [self._mapped_bearing(self._bump)])
        if self.sensor == "range" and self.time >= self._next_scan:
            rs = self.range_sensor
            self._next_scan = max(self._next_scan + 1.0 / rs.rate, self.time)  # no backlog
            b = self.body
            angles, ranges = rs.scan(self.world, b.x, b.y, b.yaw, self.rng)
            self.mapper.update_scan(od.x, od.y, angles + od.yaw, ranges, rs.max_range, rate=rs.rate)

    def run(self, duration: float, dt: float | None = None) -> None:
        """Step for ``duration`` seconds."""
        dt = 1.0 / self.rate if dt is None else float(dt)
        for _ in range(int(round(duration / dt))):
            self.step(dt)
