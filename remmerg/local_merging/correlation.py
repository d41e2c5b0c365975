"""Correlation local merger: FFT cross-correlation of wall-distance fields over yaw.

No straight lines needed: each map becomes a smooth *wall field*
``exp(-d^2 / sigma^2)`` of the distance ``d`` to its nearest occupied cell,
centred on its known cells (unknown cells are 0, so they neither help nor hurt:
wall on wall and open space on open space add, wall on open space subtracts).
For every yaw on a grid fine enough for the coarse map, map b's field is rotated
and the translation maximising the cross-correlation with map a's field is read
off one FFT product. The best peaks over all yaws are refined at full resolution
by EvaLIM hill-climbing (coarse to fine) and scored by EvaLIM.

Cost: one forward FFT of a per pair, then one rotation, forward FFT and inverse
FFT of a few hundred thousand points per yaw; the coarse level keeps the larger
map ``coarse_cells`` across whatever the map size, so the time per pair grows only
with the EvaLIM refinement.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..maps.grid import OCCUPIED, UNKNOWN, Lattice, OccupancyGrid
from ..maps.transform import Rigid2D
from .evalim import EvalResult
from .local_merger import Candidate, LocalMerger, MergeOptions, MergeResult, register_merger
from .refinement import WallIcp, polish
from .views import MapView, block_any, pair_views

__all__ = ["CorrelationMerger", "sharpen", "sharpen_kept", "wall_field"]

#: Fewest occupied cells (at the coarse level) in each map worth correlating.
MIN_WALL_CELLS = 10


def _pool(mask: NDArray[np.bool_], f: int) -> NDArray[np.bool_]:
    """Block-wise any() by factor ``f`` (the last partial blocks included)."""
    if f == 1:
        return mask
    h, w = mask.shape
    hp, wp = -(-h // f) * f, -(-w // f) * f
    padded = np.zeros((hp, wp), bool)
    padded[:h, :w] = mask
    return block_any(padded, f)


def wall_field(occupied: NDArray[np.bool_], known: NDArray[np.bool_],
               sigma: float) -> NDArray[np.float32]:
    """Centred wall field: ``exp(-d^2/sigma^2)`` minus its mean over known cells, 0 elsewhere.

    ``d`` is the Euclidean distance (in cells) to the nearest occupied cell.
    """
    d = cv2.distanceTransform(np.where(occupied, 0, 1).astype(np.uint8), cv2.DIST_L2, 3)
    d = np.minimum(d, 8.0 * sigma)  # no wall at all: distanceTransform gives ~FLT_MAX
    g = np.exp(-(d * d) / (sigma * sigma)).astype(np.float32)
    known = known | occupied
    if not known.any():
        return np.zeros(occupied.shape, np.float32)
    g -= np.float32(g[known].mean())
    g[~known] = 0.0
    return g


@dataclass(frozen=True, slots=True)
class _Coarse:
    field: NDArray[np.float32]
    lattice: Lattice
    walls: int


def _coarse(view: MapView, f: int, sigma: float) -> _Coarse:
    occ = _pool(view.states == OCCUPIED, f)
    known = _pool(view.states != UNKNOWN, f)
    lat = Lattice(occ.shape, view.lattice.resolution * f, view.lattice.origin)
    return _Coarse(wall_field(occ, known, sigma), lat, int(np.count_nonzero(occ)))


@dataclass(frozen=True, slots=True)
class _Peak:
    value: float
    yaw: float
    shift: tuple[float, float]  # (x, y) pixel shift of the rotated b canvas in a


def _top_peaks(corr: NDArray[np.float32], n: int, radius: int) -> list[tuple[float, int, int]]:
    """The ``n`` highest values of ``corr`` at least ``radius`` apart: (value, row, col)."""
    c = corr.copy()
    out = []
    for _ in range(n):
        _, v, _, (x, y) = cv2.minMaxLoc(c)
        out.append((float(v), y, x))
        c[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1] = -np.inf
    return out


class _YawSearch:
    """FFT cross-correlation of a's field with b's field rotated by each yaw."""

    def __init__(self, fa: NDArray[np.float32], fb: NDArray[np.float32]) -> None:
        self.side = int(math.ceil(math.hypot(*fb.shape))) + 2
        self.size = (cv2.getOptimalDFTSize(fa.shape[0] + self.side),
                     cv2.getOptimalDFTSize(fa.shape[1] + self.side))
        pa = np.zeros(self.size, np.float32)
        pa[:fa.shape[0], :fa.shape[1]] = fa
        self.spec_a = cv2.dft(pa)
        self.fb = fb
        self.centre_b = ((fb.shape[1] - 1) / 2.0, (fb.shape[0] - 1) / 2.0)

    def rotation(self, yaw: float) -> NDArray[np.float64]:
        """3x3 pixel transform: b pixels -> the rotated canvas (centre to centre)."""
        c, s = math.cos(yaw), math.sin(yaw)
        half = (self.side - 1) / 2.0
        bx, by = self.centre_b
        return np.array([[c, -s, half - (c * bx - s * by)], [s, c, half - (s * bx + c * by)],
                         [0, 0, 1.0]])

    def peaks(self, yaw: float, n: int, radius: int) -> list[_Peak]:
        m = self.rotation(yaw)[:2]
        canvas = np.zeros(self.size, np.float32)
        canvas[:self.side, :self.side] = cv2.warpAffine(
            self.fb, m, (self.side, self.side), flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        prod = cv2.mulSpectrums(self.spec_a, cv2.dft(canvas), 0, conjB=True)
        corr = np.asarray(cv2.idft(prod, flags=cv2.DFT_REAL_OUTPUT), np.float32)
        out = []
        for v, r, c in _top_peaks(corr, n, radius):
            # Circular index -> signed shift (a pixel = canvas pixel + shift).
            dy = r - self.size[0] if r >= self.size[0] - self.side else r
            dx = c - self.size[1] if c >= self.size[1] - self.side else c
            out.append(_Peak(v, yaw, (float(dx), float(dy))))
        return out


def _select(peaks: list[_Peak], k: int, yaw_sep: float, dist_sep: float) -> list[_Peak]:
    """The ``k`` best peaks, greedily dropping those near a better one in yaw and shift."""
    chosen: list[_Peak] = []
    for p in sorted(peaks, key=lambda p: -p.value):
        if p.value <= 0:
            break
        if any(abs(math.remainder(p.yaw - q.yaw, 2 * math.pi)) <= yaw_sep
               and math.dist(p.shift, q.shift) <= dist_sep for q in chosen):
            continue
        chosen.append(p)
        if len(chosen) >= k:
            break
    return chosen


class _Level:
    """Both maps' wall fields at one pyramid level (``f`` fine cells per cell)."""

    def __init__(self, va: MapView, vb: MapView, f: int, sigma: float) -> None:
        self.a, self.b = _coarse(va, f, sigma), _coarse(vb, f, sigma)
        self.ma = self.a.lattice.pixel_to_world_matrix()
        self.mb = self.b.lattice.pixel_to_world_matrix()
        self.f = f

    def to_world(self, pixel: NDArray[np.float64]) -> Rigid2D:
        return Rigid2D.from_matrix(self.ma @ pixel @ np.linalg.inv(self.mb))

    def to_pixel(self, t: Rigid2D) -> NDArray[np.float64]:
        return np.asarray(np.linalg.inv(self.ma) @ t.matrix() @ self.mb)

    def best_shift(self, pixel: NDArray[np.float64], r: int) -> tuple[float, NDArray[np.float64]]:
        """Best correlation of b placed by ``pixel`` shifted by up to ``r`` pixels each way."""
        fa, fb = self.a.field, self.b.field
        h, w = fa.shape
        m = pixel.copy()
        m[:2, 2] += r
        warped = cv2.warpAffine(fb, m[:2], (w + 2 * r, h + 2 * r), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        rows = np.flatnonzero(warped.any(axis=1))
        cols = np.flatnonzero(warped.any(axis=0))
        if rows.size == 0:
            return -math.inf, pixel
        y0, y1 = max(0, rows[0] - 2 * r), min(h, rows[-1] + 1)
        x0, x1 = max(0, cols[0] - 2 * r), min(w, cols[-1] + 1)
        if y1 - y0 < 1 or x1 - x0 < 1:
            return -math.inf, pixel
        corr = cv2.matchTemplate(warped[y0:y1 + 2 * r, x0:x1 + 2 * r], fa[y0:y1, x0:x1],
                                 cv2.TM_CCORR)
        _, v, _, (u, q) = cv2.minMaxLoc(corr)
        out = pixel.copy()
        out[0, 2] += r - u
        out[1, 2] += r - q
        return float(v), out


def _turn(t: Rigid2D, about: NDArray[np.float64], angle: float) -> Rigid2D:
    """``t`` followed by a rotation of ``angle`` about the point ``about`` (a's frame)."""
    c, s = math.cos(angle), math.sin(angle)
    px, py = float(about[0]), float(about[1])
    rot = Rigid2D(px - (c * px - s * py), py - (s * px + c * py), angle)
    return rot @ t


class CorrelationMerger(LocalMerger):
    """Rotational search of FFT cross-correlations of wall fields, refined coarse to fine.

    Parameters
    ----------
    coarse_cells
        Size (cells) of the larger map's known area at the coarse level.
    sigma
        Width of the wall field, in cells of each level.
    yaw_step
        Degrees between searched yaws; None picks one from the coarse map size
        (about one coarse cell of arc at the map's edge).
    peaks
        Correlation peaks taken from the coarse search to the finer levels.
    keep
        Poses kept after the finest level (best correlation first, near ones dropped).
    full_cells
        Maps up to this size (cells) are correlated down to full resolution;
        larger ones stop at the level that keeps them this size, then wall ICP.
    """

    name = "correlation"

    def __init__(self, *, coarse_cells: int = 96, sigma: float = 1.5,
                 yaw_step: float | None = None, peaks: int = 10, keep: int = 10,
                 full_cells: int = 400) -> None:
        self.coarse_cells, self.sigma, self.yaw_step = coarse_cells, sigma, yaw_step
        self.n_peaks, self.keep, self.full_cells = peaks, keep, full_cells

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions) -> list[Candidate] | MergeResult:
        views = pair_views(a, b)
        if views is None:
            return MergeResult((), "a map has no known cells", self.name)
        va, vb = views
        res = va.lattice.resolution
        f = max(1, math.ceil(max(*va.states.shape, *vb.states.shape) / self.coarse_cells))
        top = _Level(va, vb, f, self.sigma)
        stats = {"factor": float(f), "walls_a": float(top.a.walls), "walls_b": float(top.b.walls)}
        if min(top.a.walls, top.b.walls) < MIN_WALL_CELLS:
            return MergeResult((), f"too few occupied cells to correlate ({top.a.walls} and "
                                   f"{top.b.walls} at {f}x coarser, need {MIN_WALL_CELLS})",
                               self.name, stats)
        search = _YawSearch(top.a.field, top.b.field)
        step = math.radians(self.yaw_step) if self.yaw_step else \
            min(math.radians(3.0), 1.0 / (0.5 * max(top.b.field.shape)))
        n_yaw = int(math.ceil(2 * math.pi / step))
        found = [p for i in range(n_yaw)
                 for p in search.peaks(-math.pi + i * 2 * math.pi / n_yaw, 2, 3)]
        best = _select(found, self.n_peaks, 2.5 * step, 3.0)
        stats["yaws"] = float(n_yaw)
        poses = []
        for p in best:
            pix = search.rotation(p.yaw)
            pix[0, 2] += p.shift[0]
            pix[1, 2] += p.shift[1]
            poses.append(top.to_world(pix))
        # Full-resolution correlation rounds cost as much as the map's area; past
        # ``full_cells`` the descent stops a level short and wall ICP finishes.
        finest = max(1, math.ceil(max(*va.states.shape, *vb.states.shape) / self.full_cells))
        poses = self._descend(va, vb, f, step, poses, finest)
        if finest > 1:
            icp = WallIcp(va, vb)
            refined: list[Rigid2D] = []
            for t in poses:  # poses that ICP brings together are scored once
                t = icp.refine(t)
                if not any(t.close_to(o, dist=res, angle=math.radians(1.0)) for o in refined):
                    refined.append(t)
            poses = refined
        ev = options.evaluator(a, b)
        cands = polish([Candidate.scored(t, ev.evaluate(t), self.name) for t in poses],
                       ev.evaluate, res, options.threshold)
        return MergeResult(tuple(cands), "", self.name, stats)

    def _descend(self, va: MapView, vb: MapView, f: int, step: float,
                 poses: list[Rigid2D], finest: int) -> list[Rigid2D]:
        """Refine poses level by level (f/3, f/9, ..., finest): yaw +/- half a
        step, best shift; one more finer round at the finest level."""
        centre_b = vb.lattice.cell_to_world(vb.states.shape[0] / 2, vb.states.shape[1] / 2)
        while f > finest:
            nf = max(finest, f // 3)
            level = _Level(va, vb, nf, self.sigma)
            r = int(math.ceil(f / nf)) + 1
            step /= 2.0
            scored = []
            for t in poses:
                v, t = _yaw_shift(level, t, t.apply(centre_b), step, r)
                if nf == finest:
                    v, t = _yaw_shift(level, t, t.apply(centre_b), step / 3, 2)
                scored.append((v, t))
            scored.sort(key=lambda x: -x[0])
            poses = [t for _, t in scored]
            f = nf
        return _suppress(poses, self.keep, 6 * va.lattice.resolution, math.radians(3.0))


def _yaw_shift(level: _Level, t: Rigid2D, about: NDArray[np.float64], step: float,
               r: int) -> tuple[float, Rigid2D]:
    """Best of yaw -step, 0, +step and the parabola's vertex through them, each with its
    best shift of up to ``r`` pixels; returns (correlation, pose)."""
    tries = {d: level.best_shift(level.to_pixel(_turn(t, about, d)), r) for d in (-step, 0.0, step)}
    lo, mid, hi = (tries[d][0] for d in (-step, 0.0, step))
    curve = lo - 2 * mid + hi
    if curve < 0 and math.isfinite(curve):
        d = float(np.clip(0.5 * step * (lo - hi) / curve, -step, step))
        if min(abs(d - k) for k in tries) > step / 8:
            tries[d] = level.best_shift(level.to_pixel(_turn(t, about, d)), r)
    v, pix = max(tries.values(), key=lambda x: x[0])
    return v, level.to_world(pix)


def sharpen(va: MapView, vb: MapView, poses: list[Rigid2D], *, sigma: float = 1.5,
            steps_deg: tuple[float, ...] = (0.5, 0.2), window: int | None = None) -> list[Rigid2D]:
    """Poses moved to the best full-resolution wall-field correlation nearby.

    For each yaw step: yaw -/0/+ the step (and the parabola's vertex), each with
    its best shift of up to 2 cells. Sharper than ICP on curved walls, where ICP
    can slide a cell along an arc; costs a few template matches of the overlap.
    ``window`` (cells): correlate only a square of at most this side around the
    centre of the overlap of each pose (None: all of it), so the cost stops
    growing with the maps' area; a window of a few hundred cells still fixes
    the pose to a fraction of a cell.
    """
    out = []
    for t in poses:
        wa, wb = (va, vb) if window is None else _overlap_window(va, vb, t, window)
        level = _Level(wa, wb, 1, sigma)
        centre_b = wb.lattice.cell_to_world(wb.states.shape[0] / 2, wb.states.shape[1] / 2)
        for d in steps_deg:
            _, t = _yaw_shift(level, t, t.apply(centre_b), math.radians(d), 2)
        out.append(t)
    return out


def sharpen_kept(va: MapView, vb: MapView, c: Candidate,
                 evaluate: Callable[[Rigid2D], EvalResult], margin: float, merger: str,
                 window: int | None = None) -> Candidate:
    """``c`` moved by :func:`sharpen`, kept unless its EvaLIM is lower than ``c``'s
    by more than ``margin`` (then ``c`` itself); the moved one is named ``merger``."""
    t = sharpen(va, vb, [c.transform], window=window)[0]
    r = evaluate(t)
    return Candidate.scored(t, r, merger) if r.score >= c.score - margin else c


def _crop(view: MapView, box: tuple[int, int, int, int]) -> MapView:
    r0, c0, r1, c1 = box
    return MapView(view.states[r0:r1, c0:c1], view.lattice.sub(r0, c0, r1 - r0, c1 - c0))


def _box(view: MapView, world: NDArray[np.float64], margin: int,
         limit: int | None = None) -> tuple[int, int, int, int] | None:
    """Cells of ``view`` spanned by the world points plus ``margin``, clipped to the
    view and, with ``limit``, to a square of that side about the span's centre."""
    rc = view.lattice.world_to_cell(world)
    lo, hi = rc.min(axis=0) - margin, rc.max(axis=0) + margin + 1
    if limit is not None:
        mid = (lo + hi) // 2
        lo, hi = np.maximum(lo, mid - limit // 2), np.minimum(hi, mid + limit // 2)
    h, w = view.states.shape
    r0, c0 = max(0, int(lo[0])), max(0, int(lo[1]))
    r1, c1 = min(h, int(hi[0])), min(w, int(hi[1]))
    return (r0, c0, r1, c1) if r1 - r0 >= 8 and c1 - c0 >= 8 else None


def _overlap_window(va: MapView, vb: MapView, t: Rigid2D, side: int) -> tuple[MapView, MapView]:
    """Both views cropped to at most ``side`` cells around where b, placed by ``t``,
    covers a (a 12-cell margin keeps every tried shift inside); the views
    themselves when they are that small already or do not meet."""
    if max(*va.states.shape, *vb.states.shape) <= side:
        return va, vb
    box_a = _box(va, t.apply(vb.lattice.corners_world()), 0, side)
    if box_a is None:
        return va, vb
    wa = _crop(va, box_a)
    box_b = _box(vb, t.inverse().apply(wa.lattice.corners_world()), 12)
    if box_b is None:
        return va, vb
    return _crop(va, _box(va, wa.lattice.corners_world(), 12) or box_a), _crop(vb, box_b)


def _suppress(poses: list[Rigid2D], keep: int, dist: float, angle: float) -> list[Rigid2D]:
    """Best-first poses without those near a better one (EvaLIM is flat within ~d_max
    cells, so near-duplicates would be ordered by noise; the correlation decides)."""
    out: list[Rigid2D] = []
    for t in poses:
        if not any(t.close_to(o, dist=dist, angle=angle) for o in out):
            out.append(t)
    return out[:keep]


register_merger("correlation", CorrelationMerger)
