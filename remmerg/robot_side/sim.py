"""A fleet simulator, pure and stepped by the caller: world, robots, sensors, mapping.

Pieces (each usable alone; the robot node and the Roomba emulator use them)::

    world = World.from_grid(grid)          # occupied and unknown cells are walls
    world.clearance(x, y)                  # metres from (x, y) to the nearest wall
    world.collides(x, y, radius)           # would a disc there touch a wall?
    world.nearest_wall(x, y)               # (x, y) of the nearest wall cell's centre
    world.raycast(x, y, angles, max_range) # ranges, inf where no return

    body = DiffDrive(Rigid2D(x, y, yaw))   # true pose in the world frame
    contact = body.step(v_left, v_right, dt, world)  # -> bump bearing or None
    body.last_travel                       # (left, right) wheel travel of the step

    robot = SimRobot(world, start, seed=1, sensor="bump" | "range")
    robot.step(dt)          # explore (remmerg.robot_side.explorer), sense, update odometry and map
    robot.pose              # estimated pose in the robot's map frame
    robot.true_pose         # true pose in the world frame
    robot.map               # OccupancyGrid, in the robot's map frame
    robot.map_to_world      # p_world = map_to_world.apply(p_map)

    start_poses(world, n, rng, spread=5.0)  # true start poses in free space, close by
    generate_rooms(seed)                    # a building of rooms joined by doors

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

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import MapFormatError
from ..maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from ..maps.transform import Rigid2D, wrap_angle
from .explorer import Explorer, ExplorerParams
from .mapping import FilterParams, Mapper

__all__ = [
    "World",
    "RobotGeometry",
    "DiffDrive",
    "OdometryNoise",
    "Odometry",
    "RangeSensor",
    "Explorer",
    "ExplorerParams",
    "SimRobot",
    "generate_rooms",
    "start_poses",
]


# --------------------------------------------------------------------------- world
class World:
    """Static walls on a lattice; queries in the world frame (metres).

    Use :meth:`from_grid`. Cells outside the grid are walls.
    """

    def __init__(self, wall: NDArray[np.bool_], grid: OccupancyGrid) -> None:
        self.wall = np.ascontiguousarray(wall, dtype=bool)
        self.grid = grid
        self.lattice = grid.lattice
        self.resolution = grid.resolution
        o = grid.origin
        self._ox, self._oy = o.x, o.y
        self._c, self._s = math.cos(o.yaw), math.sin(o.yaw)
        self.rows, self.cols = self.wall.shape
        self._padded: dict[int, NDArray[np.bool_]] = {}
        self._steps: dict[float, NDArray[np.float64]] = {}
        free = (~self.wall).astype(np.uint8)
        if free.size and free.any() and not free.all():
            d = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            _, labels = cv2.distanceTransformWithLabels(
                free, cv2.DIST_L2, cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL)
            lut = np.zeros(int(labels.max()) + 1, np.int64)
            labels = np.asarray(labels, np.int64)
            lut[labels[self.wall]] = np.flatnonzero(self.wall.reshape(-1))
            self._nearest = lut[labels]
        else:
            d = np.zeros(self.wall.shape, np.float32) if not free.any() else \
                np.full(self.wall.shape, float(sum(self.wall.shape)), np.float32)
            self._nearest = np.zeros(self.wall.shape, np.int64)
        # Distance from a cell centre to the nearest wall cell's boundary, in metres.
        self._clear = np.maximum(d - 0.5, 0.0).astype(np.float32) * np.float32(self.resolution)
        self._clear[self.wall] = 0.0

    @classmethod
    def from_grid(cls, grid: OccupancyGrid, *, unknown_is_wall: bool = True) -> World:
        """A world whose walls are the grid's occupied cells (and unknown ones)."""
        if not isinstance(grid, OccupancyGrid):
            raise MapFormatError("World.from_grid takes an OccupancyGrid")
        s = grid.states()
        wall = (s == OCCUPIED) | ((s == UNKNOWN) if unknown_is_wall else False)
        if not np.any(s == FREE):
            raise MapFormatError("the world map has no free cells")
        return cls(wall, grid)

    # -- cell lookups -------------------------------------------------------
    def _cell(self, x: float, y: float) -> tuple[int, int]:
        dx, dy = x - self._ox, y - self._oy
        u = (self._c * dx + self._s * dy) / self.resolution
        v = (-self._s * dx + self._c * dy) / self.resolution
        return math.floor(v), math.floor(u)

    def _cells(self, pts: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        dx, dy = pts[..., 0] - self._ox, pts[..., 1] - self._oy
        u = (self._c * dx + self._s * dy) / self.resolution
        v = (-self._s * dx + self._c * dy) / self.resolution
        return np.floor(v).astype(np.int64), np.floor(u).astype(np.int64)

    def clearance(self, x: float, y: float) -> float:
        """Metres from (x, y) to the nearest wall (to a cell's accuracy); 0 in a wall."""
        r, c = self._cell(x, y)
        if 0 <= r < self.rows and 0 <= c < self.cols:
            return float(self._clear[r, c])
        return 0.0

    def collides(self, x: float, y: float, radius: float) -> bool:
        """True when a disc of ``radius`` at (x, y) would touch a wall."""
        return self.clearance(x, y) < radius

    def is_wall(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Wall test of many points (..., 2); outside the grid counts as wall."""
        r, c = self._cells(np.asarray(points, np.float64))
        inside = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        out = np.ones(r.shape, bool)
        out[inside] = self.wall[r[inside], c[inside]]
        return out

    def nearest_wall(self, x: float, y: float) -> tuple[float, float]:
        """World (x, y) of the centre of the wall cell nearest to (x, y)."""
        r, c = self._cell(x, y)
        r = min(max(r, 0), self.rows - 1)
        c = min(max(c, 0), self.cols - 1)
        flat = int(self._nearest[r, c])
        wr, wc = divmod(flat, self.cols)
        p = self.lattice.cell_to_world(wr, wc)
        return float(p[0]), float(p[1])

    def raycast(self, x: float, y: float, angles: ArrayLike, max_range: float) -> NDArray[np.float64]:
        """Range along each world-frame angle to the first wall; ``inf`` beyond ``max_range``.

        Marches in half-cell steps, so ranges are good to about half a cell.
        """
        a = np.asarray(angles, np.float64).reshape(-1)
        res = self.resolution
        pad = int(math.ceil(max_range / res)) + 2
        padded = self._padded.get(pad)
        if padded is None:
            padded = self._padded.setdefault(pad, np.pad(self.wall, pad, constant_values=True))
        s = self._steps.get(max_range)
        if s is None:  # sample distances along a ray, in cells
            s = self._steps.setdefault(max_range, np.arange(0.5, max_range / res + 0.5, 0.5))
        # No wall lies closer than the clearance: start marching there (about a
        # third of the work in rooms).
        skip = int(2.0 * (self.clearance(x, y) / res - 1.0))
        if skip > 0:
            s = s[skip:]
            if s.size == 0:
                return np.full(a.size, np.inf)
        dx, dy = x - self._ox, y - self._oy
        u0 = (self._c * dx + self._s * dy) / res + pad
        v0 = (-self._s * dx + self._c * dy) / res + pad
        rel = a - math.atan2(self._s, self._c)
        cu = np.floor(u0 + np.cos(rel)[:, None] * s).astype(np.intp)
        cv = np.floor(v0 + np.sin(rel)[:, None] * s).astype(np.intp)
        if u0 < pad or v0 < pad or u0 >= pad + self.cols or v0 >= pad + self.rows:
            np.clip(cu, 0, padded.shape[1] - 1, out=cu)
            np.clip(cv, 0, padded.shape[0] - 1, out=cv)
        hit = padded.reshape(-1)[cv * padded.shape[1] + cu]
        first = np.argmax(hit, axis=1)
        found = hit[np.arange(a.size), first]
        rng = (s[first] - 0.25) * res
        return np.where(found & (rng <= max_range), rng, np.inf)

    def free_mask(self, radius: float) -> NDArray[np.bool_]:
        """Cells where a disc of ``radius`` fits (with a quarter-cell of slack)."""
        return self._clear >= radius + 0.25 * self.resolution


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


# --------------------------------------------------------------------------- set-up
def start_poses(world: World, n: int, rng: np.random.Generator, *, radius: float = 0.17,
                spread: float | None = None, separation: float = 0.6) -> list[Rigid2D]:
    """``n`` true start poses in the largest free region of ``world``.

    With ``spread`` (metres) all starts lie within that distance of one random
    deployment point, so the robots explore overlapping areas.
    """
    free = world.free_mask(radius + 0.05).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(free, connectivity=8)
    if count <= 1:
        raise MapFormatError("the world has no free space wide enough for a robot")
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    rows, cols = np.nonzero(labels == big)
    pts = world.lattice.cell_to_world(rows, cols)
    if spread is not None:
        centre = pts[int(rng.integers(pts.shape[0]))]
        near = np.hypot(*(pts - centre).T) <= spread
        pts = pts[near]
    chosen: list[NDArray[np.float64]] = []
    for _ in range(200 * n):
        if len(chosen) == n:
            break
        p = pts[int(rng.integers(pts.shape[0]))]
        if all(math.hypot(*(p - q)) >= separation for q in chosen):
            chosen.append(p)
    while len(chosen) < n:  # crowded: accept overlaps rather than fail
        chosen.append(pts[int(rng.integers(pts.shape[0]))])
    return [Rigid2D(float(p[0]), float(p[1]), float(rng.uniform(-math.pi, math.pi))) for p in chosen]


def generate_rooms(seed: int, *, rows: int = 2, cols: int = 3, size: tuple[float, float] = (3.5, 6.0),
                   resolution: float = 0.05, door: float = 1.0, boxes: int = 2,
                   wall: float = 0.1) -> OccupancyGrid:
    """A building of ``rows`` x ``cols`` rooms joined by doors, with box obstacles.

    Room sides are drawn from ``size`` (metres), every internal wall between two
    rooms has one door, and each room holds up to ``boxes`` boxes kept clear of the
    walls. Returns a tri-state grid (no unknown cells), origin at (0, 0).
    """
    rng = np.random.default_rng(seed)
    w = rng.uniform(*size, cols)
    h = rng.uniform(*size, rows)
    xs = np.concatenate([[0.0], np.cumsum(w)])
    ys = np.concatenate([[0.0], np.cumsum(h)])
    t = max(1, round(wall / resolution))
    k = 1.0 / resolution

    def cell(v: float) -> int:
        return int(round(v * k)) + t

    grid = np.full((cell(ys[-1]) + t, cell(xs[-1]) + t), FREE, np.int8)
    occ = grid == OCCUPIED  # all False, same shape
    occ[:t], occ[-t:], occ[:, :t], occ[:, -t:] = True, True, True, True
    dn = int(round(door * k))
    for j in range(1, cols):  # vertical walls, one door per room they bound
        c = cell(xs[j])
        occ[:, c - t // 2:c - t // 2 + t] = True
        for i in range(rows):
            r = int(rng.integers(cell(ys[i]) + t + 2, max(cell(ys[i]) + t + 3, cell(ys[i + 1]) - t - dn - 2)))
            occ[r:r + dn, c - t // 2:c - t // 2 + t] = False
    for i in range(1, rows):
        r = cell(ys[i])
        occ[r - t // 2:r - t // 2 + t, t:-t] = True
        for j in range(cols):
            c = int(rng.integers(cell(xs[j]) + t + 2, max(cell(xs[j]) + t + 3, cell(xs[j + 1]) - t - dn - 2)))
            occ[r - t // 2:r - t // 2 + t, c:c + dn] = False
    margin = 0.6
    for i in range(rows):
        for j in range(cols):
            for _ in range(int(rng.integers(0, boxes + 1))):
                bw, bh = rng.uniform(0.25, 0.8, 2)
                x0 = rng.uniform(xs[j] + margin, max(xs[j] + margin, xs[j + 1] - margin - bw))
                y0 = rng.uniform(ys[i] + margin, max(ys[i] + margin, ys[i + 1] - margin - bh))
                occ[cell(y0):cell(y0 + bh), cell(x0):cell(x0 + bw)] = True
    grid[occ] = OCCUPIED
    return OccupancyGrid.from_states(grid, resolution)
