"""Robot-side mapping: the modified binary Bayes filter of thesis 4.3.

The thesis's robots (Roomba 560, bump sensors, 10 cm cells) see an obstacle only at
the moment they touch it, but see free space (their own footprint) at every pose
update, 50 times a second. The plain binary Bayes filter (thesis eq. 4.1)::

    l_t = l_{t-1} + logit(p(x | z_t)) - l_0

lets the many 'free' updates wipe out the few 'occupied' ones, so the thesis keeps
the Bayes update only for 'occupied' measurements and, for a 'free' measurement,
subtracts a constant (eq. 4.2)::

    LogOddsDecrease = 1 / (t f)      t = 2.5 s, f = 50 Hz  ->  0.008

i.e. continuous 'free' evidence lowers a cell's log-odds by 1 in ``t`` seconds.

Thresholds (how the thesis's numbers are made to hold)
------------------------------------------------------
Cells are clamped to ``[-l_max, l_max]``. The tri-state thresholds are chosen so
that a cell holding the strongest 'occupied' belief (``l_max``) becomes 'free' after
exactly ``t f`` free observations, i.e. in ``t`` seconds at ``f`` Hz, whatever its
history::

    l_occ  = l_max / 3                       (p = 0.562 for l_max = 0.75)
    l_free = l_max - 1 + epsilon             (p = 0.438)

``l_max - l_free`` is 1 - epsilon: after ``t f - 1`` decrements the cell is still
above ``l_free``, after ``t f`` it is below. ``epsilon`` (1e-3) only keeps float32
rounding from moving the crossing by one step; it is far below one decrement at
any rate up to 500 Hz. With ``p_hit = 0.6`` (``logit = 0.405``) one hit makes an
unknown cell occupied, and three hits make a saturated free cell occupied again:
walls are re-learnt quickly, free space is re-learnt within ``t``.

Free-space rules
----------------
``free_rule="decrease"`` (the thesis) subtracts ``LogOddsDecrease`` per free
observation; ``free_rule="bayes"`` applies the symmetric Bayes update with
``p_free`` (the unmodified eq. 4.1), for comparison. The range-sensor update
(:meth:`Mapper.update_scan`, a short lidar-like sensor, standard inverse sensor
model: cells before the return are free, the return cell occupied, nothing beyond)
uses the same rule for the free cells along each ray. Each channel observes at its
own rate, so a channel observing at ``f'`` Hz decreases by ``1 / (t f')``: the
``t`` seconds hold for it too. A cell crossed by several rays of one scan is
observed once; a cell that is a return of the scan is not also made free.

Frames
------
A :class:`Mapper` maps in one fixed frame (the robot's odometry frame: by default
its start pose is the origin). The array grows by whole chunks as the robot moves,
so no extent needs to be known in advance; :meth:`Mapper.grid` returns the touched
part as an :class:`~remmerg.maps.grid.OccupancyGrid` whose origin has no yaw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D

__all__ = ["FilterParams", "Mapper", "apply_free", "apply_occupied", "disc_offsets"]

_EPSILON = 1e-3


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


@dataclass(frozen=True, slots=True)
class FilterParams:
    """Parameters of the modified binary Bayes filter.

    Parameters
    ----------
    change_time
        ``t``: seconds of continuous 'free' evidence that turn an occupied cell free.
    rate
        ``f``: observations per second of the channel these parameters serve.
    p_hit
        ``p(x | z = occupied)`` of the Bayes update on hits.
    p_free
        ``p(x | z = free)``, used only with ``free_rule="bayes"``.
    prior
        ``p(x)``, the prior (log-odds ``l_0``); 0.5 gives ``l_0 = 0``.
    l_max
        Clamp: log-odds stay in ``[-l_max, l_max]``.
    free_rule
        ``"decrease"`` (thesis 4.3) or ``"bayes"`` (plain eq. 4.1).
    """

    change_time: float = 2.5
    rate: float = 50.0
    p_hit: float = 0.6
    p_free: float = 0.4
    prior: float = 0.5
    l_max: float = 0.75
    free_rule: str = "decrease"

    def __post_init__(self) -> None:
        if not (self.change_time > 0 and self.rate > 0):
            raise ValueError("change_time and rate must be positive")
        for name in ("p_hit", "p_free", "prior"):
            p = getattr(self, name)
            if not 0.0 < p < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {p!r}")
        if not 0.0 < self.l_max < 1.0 - 2 * _EPSILON:
            # l_free = l_max - 1 + epsilon must stay negative (unknown cells are 0).
            raise ValueError(f"l_max must lie in (0, {1 - 2 * _EPSILON}), got {self.l_max!r}")
        if self.free_rule not in ("decrease", "bayes"):
            raise ValueError(f"free_rule must be 'decrease' or 'bayes', got {self.free_rule!r}")

    @property
    def decrease(self) -> float:
        """LogOddsDecrease = 1 / (t f) (thesis eq. 4.2)."""
        return 1.0 / (self.change_time * self.rate)

    @property
    def l0(self) -> float:
        return math.log(self.prior / (1.0 - self.prior))

    @property
    def hit_step(self) -> float:
        """Log-odds added by one 'occupied' observation: logit(p_hit) - l_0."""
        return math.log(self.p_hit / (1.0 - self.p_hit)) - self.l0

    @property
    def free_step(self) -> float:
        """Log-odds added by one 'free' observation (negative)."""
        if self.free_rule == "decrease":
            return -self.decrease
        return math.log(self.p_free / (1.0 - self.p_free)) - self.l0

    @property
    def l_occupied(self) -> float:
        """Tri-state threshold: a cell is occupied above this log-odds."""
        return self.l_max / 3.0

    @property
    def l_free(self) -> float:
        """Tri-state threshold: a cell is free below this (see the module docstring)."""
        return self.l_max - 1.0 + _EPSILON

    @property
    def occupied_thresh(self) -> float:
        return _sigmoid(self.l_occupied)

    @property
    def free_thresh(self) -> float:
        return _sigmoid(min(self.l_free, -_EPSILON))

    def at_rate(self, rate: float) -> FilterParams:
        """The same filter for a channel observing at ``rate`` Hz."""
        return replace(self, rate=float(rate))


def apply_occupied(lo: NDArray[np.float32], flat: NDArray[np.intp], params: FilterParams) -> None:
    """One 'occupied' observation of the cells ``flat`` (flat indices into ``lo``, unique)."""
    view = lo.reshape(-1)
    view[flat] = np.minimum(view[flat] + np.float32(params.hit_step), np.float32(params.l_max))


def apply_free(lo: NDArray[np.float32], flat: NDArray[np.intp], params: FilterParams) -> None:
    """One 'free' observation of the cells ``flat`` (flat indices into ``lo``, unique)."""
    view = lo.reshape(-1)
    view[flat] = np.maximum(view[flat] + np.float32(params.free_step), np.float32(-params.l_max))


def disc_offsets(radius: float, resolution: float) -> NDArray[np.int64]:
    """(row, col) offsets of the cells whose centres lie within ``radius`` of a cell's centre."""
    n = int(math.ceil(radius / resolution)) + 1
    dr, dc = np.mgrid[-n:n + 1, -n:n + 1]
    inside = (dr * dr + dc * dc) * resolution * resolution <= radius * radius
    return np.stack([dr[inside], dc[inside]], axis=1).astype(np.int64)


def _scan_mask(poly: NDArray[np.float64], hr: NDArray[np.intp], hc: NDArray[np.intp],
               last: int) -> tuple[int, int, NDArray[np.uint8]]:
    """Mask 0 / 1 / 2 (untouched / free / return) over a scan's bounding box.

    ``poly`` is the free polygon and (hr, hc) the return cells, in the window's pixel
    coordinates; the box is clipped to [0, last]. Returns (row0, col0, mask).
    """
    lo_c = max(0, min(int(poly[:, 0].min()), int(hc.min(initial=last))) - 1)
    lo_r = max(0, min(int(poly[:, 1].min()), int(hr.min(initial=last))) - 1)
    hi_c = min(last, max(int(poly[:, 0].max()) + 1, int(hc.max(initial=0))) + 1)
    hi_r = min(last, max(int(poly[:, 1].max()) + 1, int(hr.max(initial=0))) + 1)
    mask = np.zeros((hi_r - lo_r + 1, hi_c - lo_c + 1), np.uint8)
    pts = np.round((poly - np.array([lo_c, lo_r])) * 16).astype(np.int32)
    cv2.fillPoly(mask, [pts], 1, cv2.LINE_8, 4)
    mask[hr - lo_r, hc - lo_c] = 2
    return lo_r, lo_c, mask


class Mapper:
    """A growing log-odds map in one fixed frame, updated by the robot's sensors.

    Parameters
    ----------
    resolution
        Metres per cell (the thesis used 0.1).
    params
        Filter parameters; ``params.rate`` is the rate of footprint / bump updates.
    footprint_radius
        Robot disc radius in metres (Roomba 560: 0.17).
    chunk
        Growth step in metres when the robot nears the array's edge.
    """

    def __init__(self, resolution: float = 0.1, params: FilterParams | None = None, *,
                 footprint_radius: float = 0.17, chunk: float = 8.0) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be positive, got {resolution!r}")
        self.resolution = float(resolution)
        self.params = params or FilterParams()
        self.footprint_radius = float(footprint_radius)
        self._chunk = max(8, int(math.ceil(chunk / self.resolution)))
        n = self._chunk
        self.logodds: NDArray[np.float32] = np.zeros((2 * n, 2 * n), np.float32)
        # Cell (0, 0) of the array is cell (-off_r, -off_c) of the frame's lattice.
        self._off = np.array([n, n], np.int64)
        self._foot = disc_offsets(self.footprint_radius, self.resolution)
        self._foot_n = int(np.abs(self._foot).max())
        self._foot_cols = -1
        self._foot_flat = np.zeros(0, np.intp)
        self._touched = np.zeros(4, np.int64)  # r0, c0, r1, c1 in frame cells
        self._any = False
        self._scan_params: dict[float, FilterParams] = {}

    # -- geometry -----------------------------------------------------------
    def cell_of(self, points: ArrayLike) -> NDArray[np.int64]:
        """(row, col) frame cells of metric points (N, 2) (not array indices)."""
        p = np.asarray(points, np.float64) / self.resolution
        return np.stack([np.floor(p[..., 1]), np.floor(p[..., 0])], axis=-1).astype(np.int64)

    def _ensure(self, r0: int, c0: int, r1: int, c1: int) -> None:
        """Grow the array so frame cells [r0, r1] x [c0, c1] have storage."""
        rows, cols = self.logodds.shape
        a0 = r0 + self._off[0]
        b0 = c0 + self._off[1]
        a1 = r1 + self._off[0]
        b1 = c1 + self._off[1]
        if a0 >= 0 and b0 >= 0 and a1 < rows and b1 < cols:
            return
        k = self._chunk
        top = k * math.ceil(-a0 / k) if a0 < 0 else 0
        left = k * math.ceil(-b0 / k) if b0 < 0 else 0
        bottom = k * math.ceil((a1 - rows + 1) / k) if a1 >= rows else 0
        right = k * math.ceil((b1 - cols + 1) / k) if b1 >= cols else 0
        self.logodds = np.pad(self.logodds, ((top, bottom), (left, right)))
        self._off += np.array([top, left], np.int64)

    def _flat(self, rc: NDArray[np.int64]) -> NDArray[np.intp]:
        """Flat array indices of frame cells (storage must exist)."""
        r = rc[..., 0] + self._off[0]
        c = rc[..., 1] + self._off[1]
        return (r * self.logodds.shape[1] + c).astype(np.intp)

    def _touch(self, rc: NDArray[np.int64]) -> None:
        lo = rc.min(axis=0)
        hi = rc.max(axis=0)
        if not self._any:
            self._touched[:] = (lo[0], lo[1], hi[0], hi[1])
            self._any = True
            return
        t = self._touched
        t[0], t[1] = min(t[0], lo[0]), min(t[1], lo[1])
        t[2], t[3] = max(t[2], hi[0]), max(t[3], hi[1])

    def _cells(self, rc: NDArray[np.int64]) -> NDArray[np.intp]:
        lo = rc.min(axis=0)
        hi = rc.max(axis=0)
        self._ensure(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
        self._touch(rc)
        return self._flat(rc)

    # -- updates ------------------------------------------------------------
    def update_footprint(self, x: float, y: float, params: FilterParams | None = None) -> None:
        """'Free' observation of the cells under the robot's disc at (x, y).

        ``params`` overrides the filter parameters (e.g. another observation rate).
        """
        # Called at every pose update (50 Hz per robot): plain-int fast path.
        r = math.floor(y / self.resolution)
        c = math.floor(x / self.resolution)
        n = self._foot_n
        a, b = r + int(self._off[0]), c + int(self._off[1])
        rows, cols = self.logodds.shape
        if a - n < 0 or b - n < 0 or a + n >= rows or b + n >= cols:
            self._ensure(r - n, c - n, r + n, c + n)
            a, b = r + int(self._off[0]), c + int(self._off[1])
            cols = self.logodds.shape[1]
        if self._foot_cols != cols:
            self._foot_flat = (self._foot[:, 0] * cols + self._foot[:, 1]).astype(np.intp)
            self._foot_cols = cols
        t = self._touched
        if not self._any:
            t[:] = (r - n, c - n, r + n, c + n)
            self._any = True
        elif r - n < t[0] or c - n < t[1] or r + n > t[2] or c + n > t[3]:
            t[0], t[1] = min(t[0], r - n), min(t[1], c - n)
            t[2], t[3] = max(t[2], r + n), max(t[3], c + n)
        apply_free(self.logodds, self._foot_flat + (a * cols + b), params or self.params)

    def update_hits(self, points: ArrayLike) -> None:
        """'Occupied' observation of the cells containing metric points (N, 2)."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        if p.shape[0] == 0:
            return
        rc = np.unique(self.cell_of(p), axis=0)
        flat = self._cells(rc)  # may grow (reallocate) the array: index it afterwards
        apply_occupied(self.logodds, flat, self.params)

    def update_bumps(self, x: float, y: float, yaw: float, bearings: Sequence[float], *,
                     beyond: Sequence[float] | None = None) -> None:
        """Bump contacts: occupied at the bumper arc, at ``bearings`` (rad, robot frame).

        The contact point is taken half a cell beyond the robot's radius, so it falls
        in the cell of the obstacle rather than in the robot's own footprint.
        ``beyond`` (metres, one per bearing) moves each point further out, for
        close-range detections such as light-bumper hits a few centimetres ahead.
        """
        if len(bearings) == 0:
            return
        b = np.asarray(bearings, np.float64) + yaw
        d = np.full(b.shape, self.footprint_radius + 0.5 * self.resolution)
        if beyond is not None:
            d += np.asarray(beyond, np.float64)
        self.update_hits(np.stack([x + d * np.cos(b), y + d * np.sin(b)], axis=1))

    def update_scan(self, x: float, y: float, angles: ArrayLike, ranges: ArrayLike,
                    max_range: float, *, rate: float) -> None:
        """A range scan from (x, y): ``angles`` (frame radians) and ``ranges`` (metres).

        A range >= ``max_range`` (or not finite) is a ray with no return: its cells up
        to ``max_range`` are free. ``rate`` is the scan rate (Hz), which sets the free
        decrease (see the module docstring). Free cells are those of the polygon
        through the returns pulled one cell toward the robot (rays of a dense scan
        fill it; the pull keeps polygon edges between two returns off the wall),
        each observed once per scan; return cells are occupied and never also free.
        """
        a = np.asarray(angles, np.float64).reshape(-1)
        r = np.asarray(ranges, np.float64).reshape(-1)
        if a.size == 0:
            return
        res = self.resolution
        hit = np.isfinite(r) & (r < max_range)
        r = np.where(hit, r, max_range)
        ca, sa = np.cos(a), np.sin(a)
        n = int(math.ceil(max_range / res)) + 2
        rr, cc = math.floor(y / res), math.floor(x / res)
        self._ensure(rr - n, cc - n, rr + n, cc + n)
        a0, b0 = rr + int(self._off[0]) - n, cc + int(self._off[1]) - n
        win = self.logodds[a0:a0 + 2 * n + 1, b0:b0 + 2 * n + 1]
        # Window pixel coordinates: cell (row, col) of the window has its centre at
        # integer (col, row), as cv2 draws.
        wx, wy = x / res - (cc - n) - 0.5, y / res - (rr - n) - 0.5
        pull = np.where(hit, np.maximum(r / res - 1.0, 0.0), r / res)
        poly = np.stack([wx + pull * ca, wy + pull * sa], axis=1)
        if a.size < 3 or (a.max() - a.min()) < math.pi:
            poly = np.vstack([[wx, wy], poly])
        hc = np.floor(wx + 0.5 + (r[hit] / res) * ca[hit]).astype(np.intp)
        hr = np.floor(wy + 0.5 + (r[hit] / res) * sa[hit]).astype(np.intp)
        lo_r, lo_c, mask = _scan_mask(poly, hr, hc, 2 * n)
        sub = win[lo_r:lo_r + mask.shape[0], lo_c:lo_c + mask.shape[1]]
        params = self._scan_params.get(rate)
        if params is None:
            params = self._scan_params.setdefault(rate, self.params.at_rate(rate))
        # mask 0 / 1 / 2 = untouched / free / return; cells stay in [-l_max, l_max],
        # so clipping the whole window changes only the updated cells.
        steps = np.array([0.0, params.free_step, params.hit_step], np.float32)
        sub += steps[mask]
        np.clip(sub, np.float32(-params.l_max), np.float32(params.l_max), out=sub)
        base = np.array([rr - n + lo_r, cc - n + lo_c], np.int64)
        self._touch(np.array([[0, 0], [sub.shape[0] - 1, sub.shape[1] - 1]], np.int64) + base)

    # -- output -------------------------------------------------------------
    def grid(self, *, margin: int = 1) -> OccupancyGrid:
        """The touched part of the map (plus ``margin`` cells) as an OccupancyGrid."""
        p = self.params
        if not self._any:
            return OccupancyGrid.empty((1, 1), self.resolution,
                                       occupied_thresh=p.occupied_thresh, free_thresh=p.free_thresh)
        r0, c0, r1, c1 = (int(v) for v in self._touched)
        r0, c0, r1, c1 = r0 - margin, c0 - margin, r1 + margin, c1 + margin
        self._ensure(r0, c0, r1, c1)
        a0, b0 = r0 + int(self._off[0]), c0 + int(self._off[1])
        cells = self.logodds[a0:a0 + r1 - r0 + 1, b0:b0 + c1 - c0 + 1].copy()
        origin = Rigid2D(c0 * self.resolution, r0 * self.resolution, 0.0)
        return OccupancyGrid(cells, self.resolution, origin,
                             occupied_thresh=p.occupied_thresh, free_thresh=p.free_thresh)
