"""How firmly does an overlap pin a placement? The degeneracy test of a merge.

A placement of map B on map A is fixed by the walls the two maps share: each
matched wall point says "not across me", along its normal. If every matched
wall is parallel -- the overlap is a stretch of corridor, or the long side of a
row of shelves -- nothing holds B along the walls, and the score hardly changes
when B slides: whatever small feature happened to line up (a pillar, a door
frame, a repeat of the shelf pattern) decides the place, and on a repeated
structure it can pick the wrong repeat with a score as high as a right merge.
This is the aperture problem of scan matching; laser odometry calls it
degeneracy and measures it by the eigenvalues of the problem's information
matrix.

:func:`constraint_ratio` does the same for a map merge. It takes B's occupied
cells placed by the transform, keeps those that land on one of A's walls
(within ``tol_cells``), reads the local orientation of A's walls there (the
structure tensor of A's occupancy, each point weighted alike) and returns the
ratio of the smaller to the larger eigenvalue of their sum (``sum n n^T`` for
clean walls): about 0.5 to 1 when the shared walls run in several directions (rooms, corners,
junctions), near 0 when they all run one way. The acceptance rule
(:mod:`remmerg.acceptance`, ``AcceptRule.min_constraint``) refuses a placement
whose ratio is below its floor; the pair is tried again when its maps grow,
and a grown overlap that takes in a corner passes.

Pure numpy + OpenCV; a few milliseconds (a dilation and a gradient on a crop of A
around B, the tensors at the matched points only).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..maps.grid import OCCUPIED, OccupancyGrid
from ..maps.transform import Rigid2D

__all__ = ["DEFAULT_MIN_CONSTRAINT", "constraint_axes", "constraint_ratio"]

#: The acceptance rule's floor on the ratio (``AcceptRule.min_constraint``): the
#: weaker direction must hold at least a fifth of the stronger's wall evidence.
#: On the dev fleets' pairs the one gross merge that survived the other guards
#: (a shelf-row corridor, 7.5 m along) scored 0.14, right merges 0.17 and up (all
#: but 2 of 85 above 0.2), the unit tests' hall 0.23 (docs/bench/merge.md, round 4):
#: a safety net for corridor-only overlaps, not a proof.
DEFAULT_MIN_CONSTRAINT = 0.2

#: Occupied cells of B sampled (a large map has many).
_SAMPLES = 20000
#: Cells of margin kept around B's placed walls when cropping A.
_MARGIN = 8
#: Gaussian sigma (cells) of the smoothing that turns A's walls into normals.
_SIGMA = 2.0
#: Matched points whose wall orientation is read (evenly spaced among them).
_TENSOR_POINTS = 1000


def constraint_ratio(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D, *,
                     tol_cells: float = 1.5) -> tuple[float, int]:
    """(ratio, matched) of :func:`constraint_axes`."""
    ratio, matched, _ = constraint_axes(a, b, t, tol_cells=tol_cells)
    return ratio, matched


def constraint_axes(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D, *,
                    tol_cells: float = 1.5) -> tuple[float, int, np.ndarray]:
    """(ratio, matched): how evenly the walls shared by ``a`` and ``b`` (placed by
    ``t``) constrain the placement in every direction, and how many wall points
    matched.

    ``ratio`` is the smaller over the larger eigenvalue of the summed structure
    tensors (unit trace) of A's walls at B's matched wall points: 1 for walls in
    all directions alike, 0 for walls all parallel (or fewer than 3 matched points).
    The third value is the weakly held direction: a unit vector in A's world
    frame along which the shared walls run (the eigenvector of the smaller
    eigenvalue; (1, 0) when nothing matched).
    """
    none = np.array([1.0, 0.0])
    rb, cb = np.nonzero(b.states() == OCCUPIED)
    if rb.size == 0:
        return 0.0, 0, none
    step = max(1, rb.size // _SAMPLES)
    rc = a.lattice.world_to_cell(t.apply(b.lattice.cell_to_world(rb[::step], cb[::step])))
    rc = rc[a.lattice.contains(rc)]
    if len(rc) < 3:
        return 0.0, 0, none
    r0, c0 = np.maximum(rc.min(axis=0) - _MARGIN, 0)
    r1, c1 = np.minimum(rc.max(axis=0) + _MARGIN + 1, a.shape)
    occ = a.states()[r0:r1, c0:c1] == OCCUPIED
    if not occ.any():
        return 0.0, 0, none
    rc = rc - (r0, c0)
    # Matched: within tol_cells of one of A's wall cells (a dilation by that disk).
    k = int(tol_cells)
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    disk = (np.hypot(yy, xx) <= tol_cells).astype(np.uint8)
    near = cv2.dilate(occ.astype(np.uint8), disk)
    rc = rc[near[rc[:, 0], rc[:, 1]] > 0]
    matched = len(rc)
    if matched < 3:
        return 0.0, matched, none
    # Local wall orientation: the structure tensor of A's walls (outer products of
    # the occupancy gradient, Gaussian-averaged over _SIGMA) at each matched point,
    # each point weighted alike (unit trace). On a wall's centre line the gradient
    # itself vanishes; its outer products on both sides still give the normal.
    # Computed at (at most _TENSOR_POINTS of) the points only, not over the crop.
    rc = rc[np.linspace(0, matched - 1, min(matched, _TENSOR_POINTS)).astype(np.int64)]
    img = cv2.GaussianBlur(occ.astype(np.float32), (0, 0), 1.0)
    h = int(math.ceil(2 * _SIGMA))  # the window: +/- 2 sigma
    pad = cv2.copyMakeBorder(img, h + 1, h + 1, h + 1, h + 1, cv2.BORDER_REFLECT_101)
    gx = cv2.Sobel(pad, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(pad, cv2.CV_32F, 0, 1, ksize=3)
    dy, dx = np.mgrid[-h:h + 1, -h:h + 1]
    w = np.exp(-(dy * dy + dx * dx) / (2 * _SIGMA ** 2)).ravel()
    rows = (rc[:, 0, None] + h + 1 + dy.ravel()[None])  # (points, window)
    cols = (rc[:, 1, None] + h + 1 + dx.ravel()[None])
    px, py = gx[rows, cols], gy[rows, cols]
    jxx, jxy, jyy = (px * px) @ w, (px * py) @ w, (py * py) @ w
    tr = jxx + jyy
    ok = tr > 1e-9
    if ok.sum() < 3:
        return 0.0, matched, none
    s = np.array([[np.sum(jxx[ok] / tr[ok]), np.sum(jxy[ok] / tr[ok])],
                  [np.sum(jxy[ok] / tr[ok]), np.sum(jyy[ok] / tr[ok])]])
    (lo, hi), vecs = np.linalg.eigh(s)
    # The tensor is in image axes (x = column, y = row); rows run along A's
    # lattice y axis and columns along x, so the image vector maps to A's frame
    # through the lattice rotation.
    vx, vy = vecs[0, 0], vecs[1, 0]
    c, s_ = math.cos(a.origin.yaw), math.sin(a.origin.yaw)
    weak = np.array([c * vx - s_ * vy, s_ * vx + c * vy])
    return (float(max(lo, 0.0) / hi) if hi > 0 else 0.0), matched, weak
