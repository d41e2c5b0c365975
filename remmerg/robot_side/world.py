"""The simulated world: static walls on a lattice, and how to set one up::

    world = World.from_grid(grid)          # occupied and unknown cells are walls
    world.clearance(x, y)                  # metres from (x, y) to the nearest wall
    world.collides(x, y, radius)           # would a disc there touch a wall?
    world.is_wall(points)                  # wall test of many points
    world.nearest_wall(x, y)               # (x, y) of the nearest wall cell's centre
    world.raycast(x, y, angles, max_range) # ranges, inf where no return
    world.free_mask(radius)                # cells where a disc of that radius fits

    start_poses(world, n, rng, spread=5.0)  # true start poses in free space, close by
    generate_rooms(seed)                    # a building of rooms joined by doors

All queries are in the world frame, the one of the world grid (its YAML origin).
The simulated robots that drive in a world are in :mod:`remmerg.robot_side.sim`;
the Roomba emulator uses a world too. Everything random comes from the
``numpy.random.Generator`` (or seed) passed in: same seed, same world.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import MapFormatError
from ..maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from ..maps.transform import Rigid2D

__all__ = ["World", "generate_rooms", "start_poses"]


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
