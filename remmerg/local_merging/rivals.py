"""Rival placements of a merge: where else could map B sit on map A?

The engine's ambiguity guard refuses a merge when a *distinct* placement scores
nearly as well. Its rivals normally come from the local merger's candidate list,
but a merger that returns one consensus placement (feature matching + RANSAC)
offers none, and the wrong merges that survive are exactly the ones whose rival
was never scored: a half-turn in a symmetric hall, or a shift by one period of a
repeated structure (warehouse aisles, rows of identical rooms).

This module builds such rivals cheaply from the winning transform ``T``:

- the half-turn: ``T`` followed by a rotation of pi about the centroid of the
  overlap (where B, placed by ``T``, meets A's known cells);
- period shifts: ``T`` followed by a translation by each of the strongest peaks
  of the 2-D autocorrelation of A's occupied cells (the repeat vectors of A's
  own structure), both signs;
- other fits: ``T`` followed by each of the strongest *other* peaks of the
  cross-correlation of A's occupied cells with B's, placed by ``T`` -- where
  else, at the same rotation, B's walls land on A's (another aisle, another
  office of a row), whatever A's global period is.

Each probe is hill-climbed a little on EvaLIM (a rival one cell or one degree off
its own optimum must not look worse than it is). Pure numpy + OpenCV.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from ..maps.grid import OCCUPIED, UNKNOWN, OccupancyGrid
from ..maps.transform import Rigid2D
from .evalim import EvalResult

__all__ = ["half_turn", "other_fits", "overlap_centroid", "repeat_vectors", "probe_rival"]

#: Side (cells) of the downsampled image whose autocorrelation gives the periods.
_AC_SIDE = 256
#: Metres between two "other fits" (a shift of less is the same fit, climbed by
#: refinement; repeated structures in buildings -- rooms, aisles -- are wider).
_FIT_SEPARATION = 2.0
#: Known cells of B sampled to find the overlap centroid.
_SAMPLES = 20000


def overlap_centroid(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D) -> np.ndarray | None:
    """Centroid, in A's frame, of B's known cells placed by ``t`` that land on A's
    known cells; None when they do not meet."""
    rows, cols = np.nonzero(b.states() != UNKNOWN)
    if rows.size == 0:
        return None
    step = max(1, rows.size // _SAMPLES)
    pts = t.apply(b.lattice.cell_to_world(rows[::step], cols[::step]))
    rc = a.lattice.world_to_cell(pts)
    inside = a.lattice.contains(rc)
    if not inside.any():
        return None
    rc, pts = rc[inside], pts[inside]
    known = a.states()[rc[:, 0], rc[:, 1]] != UNKNOWN
    if not known.any():
        return None
    return np.asarray(pts[known].mean(axis=0))


def half_turn(t: Rigid2D, pivot: np.ndarray) -> Rigid2D:
    """``t`` followed by a rotation of pi about ``pivot`` (p -> 2 pivot - p)."""
    return Rigid2D(2.0 * float(pivot[0]), 2.0 * float(pivot[1]), math.pi) @ t


def repeat_vectors(a: OccupancyGrid, count: int, min_dist: float) -> list[np.ndarray]:
    """The ``count`` strongest repeat vectors (metres, A's frame) of A's occupied
    cells: peaks of their 2-D autocorrelation at least ``min_dist`` from the
    origin, one of each +/- pair, strongest first."""
    occ = (a.states() == OCCUPIED).astype(np.float32)
    if count < 1 or not occ.any():
        return []
    f = max(1, math.ceil(max(occ.shape) / _AC_SIDE))
    small = cv2.resize(occ, (max(1, occ.shape[1] // f), max(1, occ.shape[0] // f)),
                       interpolation=cv2.INTER_AREA) if f > 1 else occ
    h, w = small.shape
    spec = np.fft.rfft2(small - small.mean(), s=(2 * h, 2 * w))  # zero-padded: no wrap-around
    ac = np.fft.fftshift(np.fft.irfft2(spec * np.conj(spec), s=(2 * h, 2 * w)))
    cr, cc = h, w
    # Local maxima over a 5x5 neighbourhood, outside the central lobe.
    peak = ac >= cv2.dilate(ac.astype(np.float32), np.ones((5, 5), np.uint8))
    rr, ccs = np.nonzero(peak)
    cell = a.resolution * f
    dr, dc = rr - cr, ccs - cc
    far = np.hypot(dr, dc) * cell >= min_dist
    half = (dr > 0) | ((dr == 0) & (dc > 0))  # one of each +/- pair
    keep = far & half
    order = np.argsort(-ac[rr[keep], ccs[keep]])[:count]
    c, s = math.cos(a.origin.yaw), math.sin(a.origin.yaw)
    out = []
    for i in order:
        x, y = dc[keep][i] * cell, dr[keep][i] * cell
        out.append(np.array([c * x - s * y, s * x + c * y]))
    return out


def _raster(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    img = np.zeros(shape, np.float32)
    ix = np.rint(points).astype(np.int64)
    ok = (ix[:, 0] >= 0) & (ix[:, 0] < shape[1]) & (ix[:, 1] >= 0) & (ix[:, 1] < shape[0])
    np.add.at(img, (ix[ok, 1], ix[ok, 0]), 1.0)
    return np.minimum(img, 1.0)


def other_fits(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D, count: int,
               min_dist: float) -> list[np.ndarray]:
    """The ``count`` strongest translations (metres, A's world frame) that move B,
    placed by ``t``, onto other walls of A: peaks of the cross-correlation of the
    two maps' occupied cells (on a grid of <= ``_AC_SIDE`` cells a side) at least
    ``min_dist`` from no shift, strongest first."""
    if count < 1:
        return []
    rb, cb = np.nonzero(b.states() == OCCUPIED)
    ra, ca = np.nonzero(a.states() == OCCUPIED)
    if rb.size == 0 or ra.size == 0:
        return []
    step = max(1, rb.size // _SAMPLES)
    world = t.apply(b.lattice.cell_to_world(rb[::step], cb[::step]))
    to_a = a.origin.inverse()
    f = max(1, math.ceil(max(a.shape) / _AC_SIDE))
    cell = a.resolution * f
    pb = to_a.apply(world) / cell - 0.5  # (x, y) in A's downsampled cells
    pa = (np.column_stack([ca, ra]).astype(np.float64) + 0.5) * (a.resolution / cell) - 0.5
    lo = np.floor(np.minimum(pb.min(axis=0), 0.0))
    hi = np.ceil(np.maximum(pb.max(axis=0), pa.max(axis=0))) + 1
    shape = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
    if max(shape) > 4 * _AC_SIDE:  # B placed far off A: nothing to compare
        return []
    ia, ib = _raster(pa - lo, shape), _raster(pb - lo, shape)
    h, w = shape
    fa = np.fft.rfft2(ia, s=(2 * h, 2 * w))
    fb = np.fft.rfft2(ib, s=(2 * h, 2 * w))
    cc = np.fft.fftshift(np.fft.irfft2(fa * np.conj(fb), s=(2 * h, 2 * w))).astype(np.float32)
    peak = cc >= cv2.dilate(cc, np.ones((5, 5), np.uint8))
    rr, cs = np.nonzero(peak & (cc > 0))
    dy, dx = (rr - h) * cell, (cs - w) * cell
    # Walls make ridges of local maxima; keep the strongest peak per
    # neighbourhood of _FIT_SEPARATION (and none near no shift).
    sep = max(min_dist, _FIT_SEPARATION)
    chosen: list[tuple[float, float]] = []
    for i in np.argsort(-cc[rr, cs]):
        x, y = float(dx[i]), float(dy[i])
        if math.hypot(x, y) < sep or any(math.hypot(x - u, y - v) < sep for u, v in chosen):
            continue
        chosen.append((x, y))
        if len(chosen) >= count:
            break
    c, s_ = math.cos(a.origin.yaw), math.sin(a.origin.yaw)
    return [np.array([c * x - s_ * y, s_ * x + c * y]) for x, y in chosen]


def probe_rival(evaluate: Callable[[Rigid2D], EvalResult], a: OccupancyGrid, b: OccupancyGrid,
                t: Rigid2D, *, periods: int, min_dist: float,
                distinct: Callable[[Rigid2D, EvalResult], bool],
                refine: Callable[..., tuple[Rigid2D, EvalResult]],
                floor: float = 0.0, fits: int = 0) -> tuple[float, Rigid2D] | None:
    """Best-scoring probe placement (half-turn, +/- period shifts, the ``fits``
    strongest other fits of :func:`other_fits`) that stays a
    distinct placement from ``t`` after refinement, as (score, transform).

    ``distinct(p, result)`` says whether ``p`` (scored ``result``) counts as a
    rival: far enough from ``t``, and overlapping enough to be acceptable itself;
    ``refine(evaluate, start)`` hill-climbs a probe whose raw score reaches
    ``floor`` (a probe far below it cannot climb to a rival in a few cells, and
    refining costs ~50 evaluations). None when no probe applies.
    """
    probes: list[Rigid2D] = []
    pivot = overlap_centroid(a, b, t)
    if pivot is not None:
        probes.append(half_turn(t, pivot))
    for v in repeat_vectors(a, periods, min_dist):
        for sign in (1.0, -1.0):
            probes.append(Rigid2D(sign * float(v[0]), sign * float(v[1]), 0.0) @ t)
    for v in other_fits(a, b, t, fits, min_dist):
        probes.append(Rigid2D(float(v[0]), float(v[1]), 0.0) @ t)
    best: tuple[float, Rigid2D] | None = None
    for p in probes:
        q, r = p, evaluate(p)
        if r.score >= floor:
            q, r = refine(evaluate, p)
        if distinct(q, r) and (best is None or r.score > best[0]):
            best = (r.score, q)
    return best
