"""Grids, point sets and lookup tables behind the Hough merger's search.

Internal to :mod:`remmerg.local_merging.hough`: both maps on one resolution (the coarser of
theirs; full and max-pooled),
their occupied / free cells as world points, per-cell tables summed at many posed
point sets at once (ranking and refinement), and a's wall field for 2-D
translation search by FFT correlation. Poses are (x, y, yaw) rows mapping b's
world frame into a's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from ..maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_array
from ..maps.transform import Rigid2D

FloatArray = NDArray[np.float64]


def pool_any(mask: NDArray[np.bool_], f: int) -> NDArray[np.bool_]:
    """Block-wise any() over f x f blocks (the grid padded up to a multiple of f)."""
    if f == 1:
        return mask
    r, c = mask.shape
    # The mean of a block (INTER_AREA on exact blocks) is > 0 iff any cell is set; in
    # uint8 with set cells at 255 a single one still rounds to >= 1 while f*f <= 510.
    u8 = f * f <= 510
    m = cv2.copyMakeBorder(mask.view(np.uint8) * np.uint8(255) if u8 else mask.astype(np.float32),
                           0, -r % f, 0, -c % f, cv2.BORDER_CONSTANT, value=0)
    small = cv2.resize(m, (m.shape[1] // f, m.shape[0] // f), interpolation=cv2.INTER_AREA)
    return np.asarray(small > 0)


def subsample(points: FloatArray, n: int) -> FloatArray:
    """At most ``n`` points, evenly strided (deterministic)."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


#: The absent third matrix of ``cv2.gemm`` (its weight is 0).
_NO_MAT = np.empty((0, 0), np.float32)


class CellTable:
    """A per-cell value table of a lattice, summed at many posed point sets at once."""

    def __init__(self, values: NDArray, lat: Lattice) -> None:
        # A one-cell zero border: out-of-range points are clipped onto it.
        self.flat: NDArray[np.float32] | NDArray[np.uint8] = np.pad(values.astype(np.float32), 1).ravel()
        self.rows, self.cols = values.shape
        inv = lat.origin.inverse().matrix()
        self.w2p = inv[:2] / lat.resolution
        #: Values are ``lut[flat]`` when set (small codes, not floats, in a large table).
        self.lut: NDArray[np.float32] | None = None

    @classmethod
    def from_codes(cls, padded: NDArray[np.uint8], lut: NDArray[np.float32], lat: Lattice) -> CellTable:
        """The table of ``lat`` whose values are ``lut[code]``, from codes with a border of
        code 0 already around them (``lut[0]`` must be 0)."""
        t = cls.__new__(cls)
        t.flat = np.ascontiguousarray(padded).ravel()
        t.lut = np.asarray(lut, np.float32)
        t.rows, t.cols = padded.shape[0] - 2, padded.shape[1] - 2
        t.w2p = lat.origin.inverse().matrix()[:2] / lat.resolution
        return t

    def values(self) -> NDArray[np.float32]:
        """The table with its zero border, flattened."""
        if self.lut is None:
            return np.asarray(self.flat, np.float32)
        return np.take(self.lut, self.flat.view(np.uint8))

    def sums(self, pts: FloatArray, poses: FloatArray, chunk: int = 128) -> FloatArray:
        """For each pose (x, y, yaw), the sum of the table at the posed points (M, 2)."""
        out = np.zeros(len(poses))
        if len(pts) == 0 or len(poses) == 0:
            return out
        f32 = np.float32
        # Homogeneous points (3, M): every pose's pixel coordinates are one product.
        hom = np.vstack([pts.T.astype(f32), np.ones((1, len(pts)), f32)])
        a, off = self.w2p[:, :2], self.w2p[:, 2]
        stride = self.cols + 2
        for i in range(0, len(poses), chunk):
            p = poses[i:i + chunk]
            c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
            # pixel = A (R q + t) + off, one affine map per pose (+ 1 for the table's border):
            # rows 2k and 2k + 1 of m give pose k's column and row.
            m = np.empty((2 * len(p), 3), f32)
            m[0::2, 0] = a[0, 0] * c + a[0, 1] * s
            m[0::2, 1] = -a[0, 0] * s + a[0, 1] * c
            m[0::2, 2] = a[0, 0] * p[:, 0] + a[0, 1] * p[:, 1] + (off[0] + 1)
            m[1::2, 0] = a[1, 0] * c + a[1, 1] * s
            m[1::2, 1] = -a[1, 0] * s + a[1, 1] * c
            m[1::2, 2] = a[1, 0] * p[:, 0] + a[1, 1] * p[:, 1] + (off[1] + 1)
            # OpenCV's product, not numpy's: BLAS would take every core for it.
            xy = np.asarray(cv2.gemm(m, hom, 1.0, _NO_MAT, 0.0), np.float32)
            col = self._index(xy[0::2], self.cols + 1)
            row = self._index(xy[1::2], self.rows + 1)
            row *= stride
            row += col
            got = np.take(self.flat, row)
            out[i:i + chunk] = (got if self.lut is None else np.take(self.lut, got.view(np.uint8))).sum(axis=1)
        return out

    @staticmethod
    def _index(v: NDArray[np.float32], top: int) -> NDArray[np.int32]:
        """floor(v) clipped to [0, top]: truncation is floor for v >= 0, and any v < 0 clips to 0."""
        i = v.astype(np.int32)
        return np.clip(i, 0, top, out=i)


@dataclass
class MapView:
    """One map on the working resolution: full-resolution and pooled masks and points.

    Full-resolution occupied cells are kept as indices (a large map has many):
    :meth:`occ_sample` and :attr:`occ_centroid` give the points the search needs.
    """

    lat: Lattice
    plat: Lattice
    occ: NDArray[np.bool_]
    pocc: NDArray[np.bool_]
    pfree: NDArray[np.bool_]
    occ_count: int = field(init=False)
    occ_centroid: FloatArray = field(init=False)
    pocc_pts: FloatArray = field(init=False)
    pfree_pts: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        self._occ_flat = np.flatnonzero(self.occ)
        self.occ_count = len(self._occ_flat)
        rows, cols = np.divmod(self._occ_flat, self.occ.shape[1])
        # cell_to_world is affine: the centroid of the points is the point of the mean cell.
        self.occ_centroid = (self.lat.cell_to_world(rows.mean(), cols.mean()) if self.occ_count
                             else np.zeros(2))
        self.pocc_pts = self.plat.cell_to_world(*np.nonzero(self.pocc)).reshape(-1, 2)
        self.pfree_pts = self.plat.cell_to_world(*np.nonzero(self.pfree)).reshape(-1, 2)

    def occ_sample(self, n: int) -> FloatArray:
        """At most ``n`` occupied full-resolution cells as points, evenly strided (as :func:`subsample`)."""
        flat = self._occ_flat
        if len(flat) > n:
            flat = flat[np.linspace(0, len(flat) - 1, n).astype(np.int64)]
        rows, cols = np.divmod(flat, self.occ.shape[1])
        return self.lat.cell_to_world(rows, cols).reshape(-1, 2)


def on_resolution(grid: OccupancyGrid, res: float, states: NDArray[np.int8] | None = None
                  ) -> tuple[NDArray[np.int8], Lattice]:
    """The grid's states (or ``states``, its states given) on resolution ``res``, and their lattice.

    A coarser grid is resampled (nearest cell); a finer one is pooled: a cell of
    ``res`` is occupied when any of the grid's cells whose centres fall in it is,
    else free when any is, else unknown -- how a sensor mapping at ``res`` would
    have marked it, so both maps' walls are alike thick.
    """
    if states is None:
        states = grid.states()
    k = grid.resolution / res
    if abs(k - 1.0) <= 1e-9:
        return states, grid.lattice
    shape = (math.ceil(grid.shape[0] * k), math.ceil(grid.shape[1] * k))
    lat = Lattice(shape, res, grid.origin)
    if k > 1.0:
        return warp_array(states, grid.lattice, lat, Rigid2D.identity(), fill=UNKNOWN), lat
    # Coarse cell of each fine cell centre (the lattices share their origin).
    rows = np.minimum(((np.arange(grid.shape[0]) + 0.5) * k).astype(np.int64), shape[0] - 1)
    cols = np.minimum(((np.arange(grid.shape[1]) + 0.5) * k).astype(np.int64), shape[1] - 1)
    idx = (rows[:, None] * shape[1] + cols[None, :]).ravel()
    flat = states.ravel()
    n = shape[0] * shape[1]
    occ = np.bincount(idx[flat == OCCUPIED], minlength=n) > 0
    free = np.bincount(idx[flat == FREE], minlength=n) > 0
    out = np.full(n, UNKNOWN, np.int8)
    out[free] = FREE
    out[occ] = OCCUPIED
    return out.reshape(shape), lat


def map_view(grid: OccupancyGrid, res: float, f: int, states: NDArray[np.int8] | None = None) -> MapView:
    """The :class:`MapView` of ``grid`` on resolution ``res``, pooled by ``f`` (``states``: its states, if known)."""
    states, lat = on_resolution(grid, res, states)
    occ = states == OCCUPIED
    pocc = pool_any(occ, f)
    pfree = pool_any(states == FREE, f) & ~pocc
    plat = Lattice(pocc.shape, res * f, lat.origin)
    return MapView(lat, plat, occ, pocc, pfree)


class WallField:
    """Map a's walls (+1, blurred) and clear free space (-1/2) on a coarse world grid,
    and its DFT, for 2-D correlation against map b's rotated walls."""

    def __init__(self, va: MapView, b_pts: FloatArray, max_cells: int) -> None:
        pa = va.pocc_pts
        self.lo = pa.min(axis=0)
        span_a = pa.max(axis=0) - self.lo
        # b's extent under any rotation is at most its diameter about its centroid.
        rad_b = float(np.linalg.norm(b_pts - b_pts.mean(axis=0), axis=1).max()) if len(b_pts) else 0.0
        total = float(max(span_a.max(), 1e-9)) + 2 * rad_b
        self.cell = max(va.plat.resolution, total / max_cells)
        ha, wa = (np.floor(span_a[::-1] / self.cell).astype(int) + 1)
        nb = int(np.ceil(2 * rad_b / self.cell)) + 2
        self.shape = (cv2.getOptimalDFTSize(ha + nb), cv2.getOptimalDFTSize(wa + nb))
        self.a_shape = (int(ha), int(wa))
        walls = self._raster(pa, self.lo)
        near = cv2.dilate(walls, np.ones((3, 3), np.uint8))
        free = self._raster(va.pfree_pts, self.lo) & ~near.astype(bool)
        sigma = 0.6
        field = cv2.GaussianBlur(walls.astype(np.float32), (0, 0), sigma)
        field = field / max(float(field.max()), 1e-9) - 0.5 * free.astype(np.float32)
        self.dft = cv2.dft(field)

    def _raster(self, pts: FloatArray, lo: FloatArray) -> NDArray[np.uint8]:
        img = np.zeros(self.shape, np.uint8)
        if len(pts):
            ij = np.floor((pts - lo) / self.cell).astype(np.int64)
            ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.shape[1]) & (ij[:, 1] < self.shape[0])
            img[ij[ok, 1], ij[ok, 0]] = 1
        return img

    def correlate(self, pb: FloatArray) -> tuple[NDArray[np.float32], FloatArray]:
        """Correlation of points ``pb`` (b rotated) with a's field, and pb's raster origin."""
        first, _ = self.correlate_twins(pb, (True, False))
        assert first is not None
        return first

    def correlate_twins(self, pb: FloatArray, want: tuple[bool, bool] = (True, True)) -> tuple[
            tuple[NDArray[np.float32], FloatArray] | None, tuple[NDArray[np.float32], FloatArray] | None]:
        """Correlations with a's field of ``pb`` and of its half-turn twin ``-pb``.

        Each comes with its raster origin (None where ``want`` says so). The twin's
        raster is pb's raster flipped about its extent ``J`` (cells), whose DFT is a
        phase-shifted conjugate of pb's: its correlation is the convolution with
        pb's raster, rolled by ``J``, so both turns cost one forward DFT.
        """
        lo_b = pb.min(axis=0) if len(pb) else np.zeros(2)
        spec = cv2.dft(self._raster(pb, lo_b).astype(np.float32))
        flags = cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE
        first = twin = None
        if want[0]:
            corr = cv2.idft(cv2.mulSpectrums(self.dft, spec, 0, conjB=True), flags=flags)
            first = (np.asarray(corr, np.float32), lo_b)
        if want[1]:
            # floor((-p - lo')/cell) = J - floor((p - lo)/cell) for lo' = -(lo + (J + 1) cell).
            jx, jy = (np.floor((pb.max(axis=0) - lo_b) / self.cell).astype(np.int64) if len(pb)
                      else np.zeros(2, np.int64))
            conv = cv2.idft(cv2.mulSpectrums(self.dft, spec, 0, conjB=False), flags=flags)
            corr_t = np.roll(np.asarray(conv, np.float32), (-int(jy), -int(jx)), axis=(0, 1))
            twin = (corr_t, -(lo_b + (np.array([jx, jy], np.float64) + 1) * self.cell))
        return first, twin

    def offsets(self, pb: FloatArray, peaks: int) -> FloatArray:
        """Translations (k, 2) placing points ``pb`` on a's walls, best first."""
        return self.peak_offsets(*self.correlate(pb), peaks)

    def peak_offsets(self, corr: NDArray[np.float32], lo_b: FloatArray, peaks: int) -> FloatArray:
        """Translations (k, 2) at the ``peaks`` best local maxima of a correlation."""
        local_max = corr >= cv2.dilate(corr, np.ones((5, 5), np.uint8))
        cand = np.flatnonzero(local_max & (corr > 0))
        top = cand[np.argsort(-corr.ravel()[cand], kind="stable")[:peaks]]
        r, c = np.unravel_index(top, corr.shape)
        # Lags beyond a's extent wrap around: they are negative shifts.
        r = np.where(r >= self.a_shape[0], r - self.shape[0], r)
        c = np.where(c >= self.a_shape[1], c - self.shape[1], c)
        return (self.lo - lo_b) + np.stack([c, r], axis=1) * self.cell


def _rings() -> tuple[NDArray[np.uint8], ...]:
    """Nested kernels of the offsets within chamfer distance 1, 1.4, 2 and 2.1969 (OpenCV's
    5x5 L2 mask: steps 1, 1.4 and 2.1969); the 5x5 corners (2.8) and beyond are > 2.5."""
    i, j = np.abs(np.mgrid[-2:3, -2:3])
    cross = (i + j <= 1)[1:4, 1:4]
    box = np.ones((3, 3), bool)
    diamond = i + j <= 2
    no_corners = i + j <= 3
    return tuple(k.astype(np.uint8) for k in (cross, box, diamond, no_corners))


_RINGS = _rings()
_RING_DIST = (2.1969, 2.0, 1.4, 1.0, 0.0)


def chamfer_table(v: MapView, falloff: float = 2.5) -> CellTable:
    """1 on a wall cell, falling linearly to 0 at ``falloff`` cells from the nearest
    (OpenCV's 5x5 L2 distance transform)."""
    if falloff > 2.5:
        d = cv2.distanceTransform((~v.occ).view(np.uint8), cv2.DIST_L2, 5)
        return CellTable(np.maximum(0.0, 1.0 - d / falloff), v.lat)
    # Within 2.5 cells that distance takes 5 values: count the nested dilations that
    # reach a cell and look its weight up, instead of a full distance transform.
    walls = np.asarray(cv2.copyMakeBorder(v.occ.view(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0),
                       np.uint8)
    code = walls.copy()
    for kernel in _RINGS:
        code += np.asarray(cv2.dilate(walls, kernel), np.uint8)
    code[0, :] = code[-1, :] = 0
    code[:, 0] = code[:, -1] = 0
    dist = np.array([np.inf, *_RING_DIST], np.float32)
    weight = np.maximum(np.float32(0), np.float32(1) - dist / np.float32(falloff))
    return CellTable.from_codes(code, weight, v.lat)


def invert_poses(poses: FloatArray) -> FloatArray:
    """Inverse of each pose (x, y, yaw)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x, y = poses[:, 0], poses[:, 1]
    return np.stack([-(c * x + s * y), s * x - c * y, -poses[:, 2]], axis=1)


#: Agreement tables pack two counts in one float: known + SIM * (known and agreeing).
SIM = 4096.0


def agreement_tables(v: MapView) -> tuple[CellTable, CellTable]:
    """Tables for the other map's occupied and free cells landing on ``v``'s pooled grid."""
    k = np.ones((3, 3), np.uint8)
    known = (v.pocc | v.pfree).view(np.uint8)
    # Codes 0 (unknown), 1 (known), 2 (known and near the state); values 0, 1, 1 + SIM.
    lut = np.array([0.0, 1.0, 1.0 + SIM], np.float32)
    tables = []
    for mask in (v.pocc, v.pfree):
        near = np.asarray(cv2.dilate(mask.view(np.uint8), k), np.uint8)
        code = known + (known & near)
        padded = np.asarray(cv2.copyMakeBorder(code, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0), np.uint8)
        tables.append(CellTable.from_codes(padded, lut, v.plat))
    return tables[0], tables[1]


def split_counts(sums: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(agreeing, known) counts from sums of an agreement table."""
    sim = np.floor(sums / SIM + 1e-9)
    return sim, sums - SIM * sim


def ratio(num: FloatArray, den: FloatArray) -> FloatArray:
    return np.where(den > 0, num / np.maximum(den, 1), 0.0)


def rotate_about(poses: FloatArray, moves: FloatArray, centroid_b: FloatArray) -> FloatArray:
    """Poses (K, 3) moved by (K, M, 3) steps: translate, and turn about B's centroid."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    # The centroid of B's points as placed by each pose, in A's frame.
    qx = c * centroid_b[0] - s * centroid_b[1] + poses[:, 0]
    qy = s * centroid_b[0] + c * centroid_b[1] + poses[:, 1]
    d = moves[..., 2]
    cd, sd = np.cos(d), np.sin(d)
    tx = poses[:, None, 0] - qx[:, None]
    ty = poses[:, None, 1] - qy[:, None]
    nx = cd * tx - sd * ty + qx[:, None] + moves[..., 0]
    ny = sd * tx + cd * ty + qy[:, None] + moves[..., 1]
    return np.stack([nx, ny, poses[:, None, 2] + d], axis=-1)


def dedup_poses(poses: FloatArray, order: NDArray[np.int64], dist: float, angle: float,
                limit: int) -> FloatArray:
    """Up to ``limit`` poses in ``order``, skipping any within dist/angle of a kept one."""
    kept = np.zeros((0, 3))
    for i in order:
        p = poses[i]
        if len(kept):
            near = np.hypot(kept[:, 0] - p[0], kept[:, 1] - p[1]) <= dist
            turn = np.abs((p[2] - kept[:, 2] + math.pi) % (2 * math.pi) - math.pi) <= angle
            if (near & turn).any():
                continue
        kept = np.vstack([kept, p[None]])
        if len(kept) >= limit:
            break
    return kept
