"""Occupancy grids, their lattices, and nearest-cell warping between frames.

Conventions (DESIGN.md):

* ``array[row, col]`` with **row 0 the bottom row** (smallest y), as ROS
  ``nav_msgs/OccupancyGrid``; files store the top row first and ``mapio`` flips.
* ``origin`` is the pose of cell (0, 0)'s outer corner in the map's world frame;
  cell (r, c) covers ``[c, c+1) x [r, r+1)`` in cell units, so its centre is at
  ``origin.apply(resolution * (c + 0.5, r + 0.5))``.
* A live map keeps log-odds (float32). The tri-state view uses the ROS values
  ``OCCUPIED = 100``, ``FREE = 0``, ``UNKNOWN = -1`` (int8), derived with the
  map's occupied / free probability thresholds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import MapFormatError
from .transform import Rigid2D

__all__ = [
    "OCCUPIED",
    "FREE",
    "UNKNOWN",
    "LOGODDS_OCCUPIED",
    "LOGODDS_FREE",
    "Lattice",
    "OccupancyGrid",
    "logit",
    "warp_array",
    "warp_grid",
]

OCCUPIED = 100
FREE = 0
UNKNOWN = -1

#: Nominal log-odds given to tri-state cells (p = 0.9 / 0.1), e.g. maps read from
#: trinary files; far from both default thresholds, and opposite values cancel.
LOGODDS_OCCUPIED = float(math.log(0.9 / 0.1))
LOGODDS_FREE = -LOGODDS_OCCUPIED

#: ROS map_server defaults.
DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_FREE_THRESH = 0.196


def logit(p: float) -> float:
    """Log-odds of probability ``p`` (0 < p < 1)."""
    return math.log(p / (1.0 - p))


@dataclass(frozen=True, slots=True)
class Lattice:
    """Where a grid's cells lie: shape (rows, cols), resolution (m/cell), origin."""

    shape: tuple[int, int]
    resolution: float
    origin: Rigid2D = field(default_factory=Rigid2D.identity)

    def __post_init__(self) -> None:
        rows, cols = (int(v) for v in self.shape)
        object.__setattr__(self, "shape", (rows, cols))
        if rows < 0 or cols < 0:
            raise MapFormatError(f"negative grid shape {self.shape}")
        res = float(self.resolution)
        if not (math.isfinite(res) and res > 0):
            raise MapFormatError(f"resolution must be a positive number, got {self.resolution!r}")
        object.__setattr__(self, "resolution", res)

    @property
    def rows(self) -> int:
        return self.shape[0]

    @property
    def cols(self) -> int:
        return self.shape[1]

    def pixel_to_world_matrix(self) -> NDArray[np.float64]:
        """3x3 matrix from OpenCV pixel coords (x=col, y=row; centre of a cell at
        integers) to world coordinates."""
        r = self.resolution
        scale = np.array([[r, 0.0, 0.5 * r], [0.0, r, 0.5 * r], [0.0, 0.0, 1.0]])
        return self.origin.matrix() @ scale

    def cell_to_world(self, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.float64]:
        """World (x, y) of cell centres; returns an array of shape (..., 2)."""
        r = np.asarray(rows, dtype=np.float64)
        c = np.asarray(cols, dtype=np.float64)
        pts = np.stack([np.broadcast_to(c, np.broadcast(r, c).shape),
                        np.broadcast_to(r, np.broadcast(r, c).shape)], axis=-1)
        m = self.pixel_to_world_matrix()
        return pts @ m[:2, :2].T + m[:2, 2]

    def world_to_cell(self, points: ArrayLike) -> NDArray[np.int64]:
        """(row, col) of the cells containing world points (N, 2); may be out of range."""
        p = np.asarray(points, dtype=np.float64)
        local = self.origin.inverse().apply(p) / self.resolution
        return np.stack([np.floor(local[..., 1]), np.floor(local[..., 0])], axis=-1).astype(np.int64)

    def contains(self, rc: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which (row, col) pairs lie inside the lattice."""
        return (rc[..., 0] >= 0) & (rc[..., 0] < self.rows) & (rc[..., 1] >= 0) & (rc[..., 1] < self.cols)

    def corners_world(self) -> NDArray[np.float64]:
        """The four outer corners of the lattice in world coordinates (4, 2)."""
        r = self.resolution
        local = np.array([[0, 0], [self.cols, 0], [self.cols, self.rows], [0, self.rows]], float) * r
        return self.origin.apply(local)

    def sub(self, row0: int, col0: int, rows: int, cols: int) -> Lattice:
        """The lattice of a window starting at cell (row0, col0) (may extend outside)."""
        shift = self.origin.apply(np.array([col0, row0], float) * self.resolution)
        return Lattice((rows, cols), self.resolution, Rigid2D(shift[0], shift[1], self.origin.yaw))

    def same_as(self, other: Lattice, *, tol: float = 1e-9) -> bool:
        """True when both lattices put the same cells at the same places."""
        return (
            self.shape == other.shape
            and abs(self.resolution - other.resolution) <= tol
            and self.origin.close_to(other.origin, dist=tol, angle=tol)
        )


class OccupancyGrid:
    """A local map: log-odds cells on a lattice, plus tri-state thresholds.

    Parameters
    ----------
    logodds
        2-D array (rows, cols); converted to float32. Row 0 is the bottom row.
    resolution
        Metres per cell, positive.
    origin
        Pose of cell (0, 0)'s corner in the map's world frame.
    occupied_thresh, free_thresh
        Probability thresholds of the tri-state view (ROS semantics:
        occupied when p > occupied_thresh, free when p < free_thresh).
    """

    __slots__ = ("logodds", "lattice", "occupied_thresh", "free_thresh", "_states")

    def __init__(
        self,
        logodds: ArrayLike,
        resolution: float,
        origin: Rigid2D | None = None,
        *,
        occupied_thresh: float = DEFAULT_OCCUPIED_THRESH,
        free_thresh: float = DEFAULT_FREE_THRESH,
    ) -> None:
        arr = np.asarray(logodds)
        if arr.ndim != 2:
            raise MapFormatError(f"a grid must be 2-D, got an array of shape {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise MapFormatError(f"a grid must hold real numbers, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        if not np.isfinite(arr).all():
            raise MapFormatError("grid log-odds must be finite")
        if not (0.0 <= free_thresh <= occupied_thresh <= 1.0):
            raise MapFormatError(
                f"thresholds must satisfy 0 <= free_thresh ({free_thresh}) <= occupied_thresh ({occupied_thresh}) <= 1"
            )
        self.logodds: NDArray[np.float32] = arr
        self.lattice = Lattice(arr.shape, resolution, origin or Rigid2D.identity())
        self.occupied_thresh = float(occupied_thresh)
        self.free_thresh = float(free_thresh)
        #: (log-odds array, thresholds, tri-state) of a frozen grid (:meth:`freeze`).
        self._states: tuple[NDArray[np.float32], float, float, NDArray[np.int8]] | None = None

    _FIELDS = ("logodds", "lattice", "occupied_thresh", "free_thresh")

    def __getstate__(self) -> tuple[None, dict[str, object]]:
        # Pickles (and copies) carry the cells, not the tri-state cache.
        return None, {k: getattr(self, k) for k in self._FIELDS}

    def __setstate__(self, state: tuple[None, dict[str, object]]) -> None:
        for k, v in state[1].items():
            object.__setattr__(self, k, v)
        self._states = None

    # -- constructors -------------------------------------------------------
    @classmethod
    def empty(cls, shape: tuple[int, int], resolution: float, origin: Rigid2D | None = None,
              **kw: float) -> OccupancyGrid:
        """An all-unknown grid."""
        return cls(np.zeros(shape, np.float32), resolution, origin, **kw)

    @classmethod
    def from_states(cls, states: ArrayLike, resolution: float, origin: Rigid2D | None = None,
                    **kw: float) -> OccupancyGrid:
        """A grid from a tri-state array (OCCUPIED / FREE / UNKNOWN), nominal log-odds."""
        s = np.asarray(states)
        if s.ndim != 2:
            raise MapFormatError(f"a grid must be 2-D, got an array of shape {s.shape}")
        bad = ~np.isin(s, (OCCUPIED, FREE, UNKNOWN))
        if bad.any():
            raise MapFormatError(f"tri-state arrays hold only {OCCUPIED}, {FREE}, {UNKNOWN}")
        lo = np.zeros(s.shape, np.float32)
        lo[s == OCCUPIED] = LOGODDS_OCCUPIED
        lo[s == FREE] = LOGODDS_FREE
        return cls(lo, resolution, origin, **kw)

    # -- views --------------------------------------------------------------
    @property
    def resolution(self) -> float:
        return self.lattice.resolution

    @property
    def origin(self) -> Rigid2D:
        return self.lattice.origin

    @property
    def shape(self) -> tuple[int, int]:
        return self.lattice.shape

    def occupied_logodds(self) -> float:
        return logit_clamped(self.occupied_thresh)

    def free_logodds(self) -> float:
        return logit_clamped(self.free_thresh)

    def freeze(self) -> OccupancyGrid:
        """Make the cells read-only (this grid's own array) and return the grid.

        A frozen grid computes its tri-state view once (:meth:`states` then returns
        the same read-only array): a one-shot merge such as ``remmerg pair`` asks
        for it many times. Unfrozen grids recompute it on every call, as before.
        """
        if self.logodds.flags.owndata:
            self.logodds.setflags(write=False)
        return self

    @property
    def frozen(self) -> bool:
        """Whether the cells are read-only (:meth:`freeze`): results derived from
        them may be kept as long as the grid's lattice and thresholds stay."""
        lo = self.logodds
        return not lo.flags.writeable and lo.flags.owndata

    def states(self) -> NDArray[np.int8]:
        """Tri-state view: int8 array of OCCUPIED / FREE / UNKNOWN.

        Of a frozen grid (:meth:`freeze`), one read-only array computed once.
        """
        lo = self.logodds
        frozen = self.frozen
        got = getattr(self, "_states", None)
        if frozen and got is not None and got[0] is lo and got[1] == self.occupied_thresh \
                and got[2] == self.free_thresh:
            return got[3]
        out = states_from_logodds(lo, self.occupied_logodds(), self.free_logodds())
        if frozen:
            out.setflags(write=False)
            self._states = (lo, self.occupied_thresh, self.free_thresh, out)
        return out

    def probabilities(self) -> NDArray[np.float32]:
        """Occupancy probability of each cell."""
        return (1.0 / (1.0 + np.exp(-self.logodds.astype(np.float64)))).astype(np.float32)

    def known_count(self) -> int:
        """Number of cells that are occupied or free."""
        return int(np.count_nonzero(self.states() != UNKNOWN))

    def known_bbox(self) -> tuple[int, int, int, int] | None:
        """(row0, col0, rows, cols) of the known cells, or None if none are known."""
        return mask_bbox(self.states() != UNKNOWN)

    def copy(self) -> OccupancyGrid:
        return OccupancyGrid(self.logodds.copy(), self.resolution, self.origin,
                             occupied_thresh=self.occupied_thresh, free_thresh=self.free_thresh)

    def with_logodds(self, logodds: ArrayLike) -> OccupancyGrid:
        """Same lattice and thresholds, new cells."""
        return OccupancyGrid(logodds, self.resolution, self.origin,
                             occupied_thresh=self.occupied_thresh, free_thresh=self.free_thresh)

    def __repr__(self) -> str:
        return (f"OccupancyGrid(shape={self.shape}, resolution={self.resolution}, "
                f"origin={self.origin!r})")


def logit_clamped(p: float) -> float:
    """Log-odds of p with p clamped away from 0 and 1 (thresholds may be 0 or 1)."""
    p = min(max(p, 1e-6), 1.0 - 1e-6)
    return logit(p)


def states_from_logodds(lo: NDArray[np.float32], occ_lo: float, free_lo: float) -> NDArray[np.int8]:
    """Tri-state of log-odds cells: occupied above ``occ_lo``, free below ``free_lo``."""
    out = np.full(lo.shape, UNKNOWN, np.int8)
    out[lo > occ_lo] = OCCUPIED
    out[lo < free_lo] = FREE
    return out


def mask_bbox(mask: NDArray[np.bool_]) -> tuple[int, int, int, int] | None:
    """(row0, col0, rows, cols) of the true cells of a 2-D mask, None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1] - rows[0] + 1), int(cols[-1] - cols[0] + 1)


def pixel_map_matrix(src: Lattice, dst: Lattice, transform: Rigid2D) -> NDArray[np.float64]:
    """2x3 matrix taking dst pixel coordinates to src pixel coordinates.

    ``transform`` maps src world coordinates into dst world coordinates.
    """
    m = np.linalg.inv(src.pixel_to_world_matrix()) @ transform.inverse().matrix() @ dst.pixel_to_world_matrix()
    return m[:2, :]


def warp_array(arr: NDArray, src: Lattice, dst: Lattice, transform: Rigid2D, *, fill: float = 0) -> NDArray:
    """Resample ``arr`` (on ``src``) onto ``dst``, nearest cell, no blending of values.

    ``transform`` maps the src world frame into the dst world frame. Cells of
    ``dst`` that fall outside ``src`` get ``fill``. dtypes uint8, int16, uint16,
    float32 and float64 are warped natively; int8 via a shifted uint8 copy.
    """
    if arr.shape != src.shape:
        raise MapFormatError(f"array shape {arr.shape} does not match its lattice {src.shape}")
    if dst.rows == 0 or dst.cols == 0 or arr.size == 0:
        return np.full(dst.shape, fill, arr.dtype)
    m = pixel_map_matrix(src, dst, transform)
    if np.allclose(m[:, :2], np.eye(2), atol=1e-9) and np.allclose(m[:, 2], np.round(m[:, 2]), atol=1e-6):
        return _shift_copy(arr, int(round(m[1, 2])), int(round(m[0, 2])), dst.shape, fill)
    if arr.dtype == np.int8:
        shifted = (arr.astype(np.int16) + 128).astype(np.uint8)
        out = warp_array(shifted, src, dst, transform, fill=int(fill) + 128)
        return (out.astype(np.int16) - 128).astype(np.int8)
    if arr.dtype == np.bool_:
        return warp_array(arr.view(np.uint8), src, dst, transform, fill=int(fill)).astype(bool)
    big = max(arr.shape + dst.shape) >= 32767  # cv2.remap's limit on short coordinates
    if big:
        return _warp_numpy(arr, m, dst.shape, fill)
    return cv2.warpAffine(
        arr, m, (dst.cols, dst.rows),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=fill,
    )


def _shift_copy(arr: NDArray, drow: int, dcol: int, shape: tuple[int, int], fill: float) -> NDArray:
    """dst[r, c] = arr[r + drow, c + dcol] where defined (integer translation)."""
    out = np.full(shape, fill, arr.dtype)
    r0, c0 = max(0, -drow), max(0, -dcol)
    r1, c1 = min(shape[0], arr.shape[0] - drow), min(shape[1], arr.shape[1] - dcol)
    if r1 > r0 and c1 > c0:
        out[r0:r1, c0:c1] = arr[r0 + drow:r1 + drow, c0 + dcol:c1 + dcol]
    return out


def _warp_numpy(arr: NDArray, m: NDArray[np.float64], shape: tuple[int, int], fill: float) -> NDArray:
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    sx = np.floor(m[0, 0] * cc + m[0, 1] * rr + m[0, 2] + 0.5).astype(np.int64)
    sy = np.floor(m[1, 0] * cc + m[1, 1] * rr + m[1, 2] + 0.5).astype(np.int64)
    ok = (sx >= 0) & (sx < arr.shape[1]) & (sy >= 0) & (sy < arr.shape[0])
    out = np.full(shape, fill, arr.dtype)
    out[ok] = arr[sy[ok], sx[ok]]
    return out


def warp_grid(grid: OccupancyGrid, transform: Rigid2D, onto: Lattice) -> OccupancyGrid:
    """``grid`` placed by ``transform`` (its world frame -> onto's world frame),
    resampled nearest-cell onto the lattice ``onto``; uncovered cells are unknown."""
    lo = warp_array(grid.logodds, grid.lattice, onto, transform, fill=0.0)
    return OccupancyGrid(lo, onto.resolution, onto.origin,
                         occupied_thresh=grid.occupied_thresh, free_thresh=grid.free_thresh)
