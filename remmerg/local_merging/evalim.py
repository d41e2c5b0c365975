"""EvaLIM: evaluation of a map-merging hypothesis for locally inaccurate maps.

Thesis 3.3.2 (DESIGN.md). For a target state T in {occupied, free} the distance
grid ``D_T`` of a map is the L1 distance to its nearest T cell, where unknown
cells count as targets with base value 1, and unknown cells finally get -1::

    D_T = min(dist_to_T, 1 + dist_to_unknown);   D_T[unknown] = -1

``s_T(M1 vs M2)`` counts, over the cells where M1 is T and M2 is known, a *sim*
when ``D_T(M2) <= d_max`` and a *dis* otherwise; ``s_T = sim / (sim + dis)``,
averaged over both directions, and ``SM = w_occ s_occ + (1 - w_occ) s_free``.

``D_T <= d_max`` is the same as "a T cell lies within L1 distance d_max, or an
unknown cell within d_max - 1", so the evaluation dilates masks with a diamond
kernel instead of computing full distance grids; :func:`distance_grid` gives the
grids themselves, and the tests check that both agree.

Cells outside a map's lattice count as unknown (the evaluation pads the maps with
unknown cells), so padding a map with unknown cells never changes its score;
:func:`distance_grid` itself works on the array as given.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import MapFormatError
from ..maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, mask_bbox, warp_array
from ..maps.transform import Rigid2D

__all__ = [
    "EvalResult",
    "PairEvaluator",
    "distance_grid",
    "evalim",
    "DEFAULT_D_MAX",
    "DEFAULT_W_OCC",
    "DEFAULT_MIN_OVERLAP",
    "DEFAULT_MIN_OVERLAP_FRACTION",
]

DEFAULT_D_MAX = 2
DEFAULT_W_OCC = 0.5
#: A hypothesis whose maps share fewer known cells than this scores 0.
DEFAULT_MIN_OVERLAP = 100
#: ... or fewer than this fraction of the smaller map's known cells.
DEFAULT_MIN_OVERLAP_FRACTION = 0.1


@dataclass(frozen=True, slots=True)
class EvalResult:
    """Outcome of one evaluation. ``reason`` is empty unless the score was forced to 0."""

    score: float
    s_occ: float
    s_free: float
    overlap_cells: int
    reason: str = ""
    #: Cells behind each similarity: A occupied and B known, B occupied and A
    #: known, A free and B known, B free and A known. How finely the score is
    #: known: 0 disagreeing cells of 20 walls is not the evidence of 0 of 2000
    #: (``remmerg.local_merging.acceptance.shared_walls``).
    compared: tuple[int, int, int, int] = (0, 0, 0, 0)
    #: Of those cells, how many are similar (the four similarities' numerators):
    #: what pools the evaluations of several parts of a map into one score
    #: (:mod:`remmerg.local_merging.flex`).
    similar: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def as_dict(self) -> dict[str, float | int]:
        return {"score": self.score, "s_occ": self.s_occ, "s_free": self.s_free,
                "overlap_cells": self.overlap_cells}


def distance_grid(states: NDArray[np.int8], target: int) -> NDArray[np.int32]:
    """The thesis's adapted distance grid of a tri-state map for ``target``.

    L1 distance to the nearest ``target`` cell, unknown cells acting as targets
    with base value 1; unknown cells themselves are -1. Cells with no target at all
    in the map get a large value (``rows + cols + 2``).
    """
    s = np.asarray(states)
    if s.ndim != 2:
        raise MapFormatError(f"a grid must be 2-D, got shape {s.shape}")
    if target not in (OCCUPIED, FREE):
        raise ValueError(f"target must be OCCUPIED or FREE, got {target!r}")
    big = s.shape[0] + s.shape[1] + 2
    d_t = _l1_distance(s == target, big)
    d_u = _l1_distance(s == UNKNOWN, big) + 1
    d = np.minimum(d_t, d_u).astype(np.int32)
    d[s == UNKNOWN] = -1
    return d


def _l1_distance(targets: NDArray[np.bool_], big: int) -> NDArray[np.int32]:
    if not targets.any():
        return np.full(targets.shape, big, np.int32)
    src = np.where(targets, 0, 1).astype(np.uint8)
    d = cv2.distanceTransform(src, cv2.DIST_L1, 3)
    return np.rint(d).astype(np.int32)


@lru_cache(maxsize=16)
def _diamond(r: int) -> NDArray[np.uint8]:
    i, j = np.mgrid[-r:r + 1, -r:r + 1]
    return (np.abs(i) + np.abs(j) <= r).astype(np.uint8)


def _dilate(mask: NDArray[np.uint8], r: int) -> NDArray[np.uint8]:
    return np.asarray(cv2.dilate(mask, _diamond(r)), dtype=np.uint8)


def _near(target: NDArray[np.uint8], near_unknown: NDArray[np.uint8] | None, d_max: int) -> NDArray[np.uint8]:
    """Mask of cells whose distance-grid value is <= d_max (meaningful on known cells).

    ``near_unknown`` is the unknown mask dilated by d_max - 1 (None when d_max < 2:
    1 + dist_to_unknown <= d_max then holds only on unknown cells, which never count).
    """
    near = _dilate(target, d_max) if d_max > 0 else target
    if near_unknown is not None:
        near = near | near_unknown
    return near


class _Masks:
    """0/1 uint8 masks of one map and its near-target masks."""

    __slots__ = ("occ", "free", "known", "near_occ", "near_free")

    def __init__(self, occ: NDArray[np.uint8], free: NDArray[np.uint8], d_max: int) -> None:
        self.occ = occ
        self.free = free
        self.known = occ | free
        # One dilation of the unknown mask serves both targets.
        near_unknown = _dilate(self.known ^ np.uint8(1), d_max - 1) if d_max >= 2 else None
        self.near_occ = _near(occ, near_unknown, d_max)
        self.near_free = _near(free, near_unknown, d_max)

    @classmethod
    def from_states(cls, states: NDArray[np.int8], d_max: int) -> _Masks:
        return cls((states == OCCUPIED).view(np.uint8), (states == FREE).view(np.uint8), d_max)

    def window(self, r0: int, c0: int, r1: int, c1: int) -> tuple[NDArray[np.uint8], ...]:
        return tuple(getattr(self, n)[r0:r1, c0:c1] for n in self.__slots__)


def _padded(mask: NDArray[np.bool_], m: int) -> NDArray[np.uint8]:
    out = np.zeros((mask.shape[0] + 2 * m, mask.shape[1] + 2 * m), np.uint8)
    out[m:m + mask.shape[0], m:m + mask.shape[1]] = mask
    return out


def _grid_masks(g: OccupancyGrid) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(occupied, free) masks of a grid, straight from its log-odds (same as states())."""
    return g.logodds > g.occupied_logodds(), g.logodds < g.free_logodds()


#: Codes of the warped copy of map b (uint8 warps natively in OpenCV; 0 = fill).
_CODE_FREE, _CODE_OCC = 1, 2


def _count(*masks: NDArray[np.uint8]) -> int:
    acc = masks[0]
    for m in masks[1:]:
        acc = acc & m
    return int(np.count_nonzero(acc))


def _similarity(t: NDArray[np.uint8], known: NDArray[np.uint8],
                near: NDArray[np.uint8]) -> tuple[float, int]:
    """(sim / (sim + dis), sim + dis) over cells where one map is T (``t``) and the
    other known."""
    both = t & known
    total = int(np.count_nonzero(both))
    return _ratio(int(np.count_nonzero(both & near)), total), total


def _ratio(sim: int, total: int) -> float:
    return sim / total if total > 0 else 0.0


#: EvaLIM's ``d_max`` counts cells of the coarser map, but never cells finer than
#: this (metres). How far two maps of one place disagree is set by the robots'
#: sensors and odometry, not by the grid a user chose: at the thesis's d_max 2, a
#: 0.03 m map would otherwise be allowed 6 cm where a 0.05 m one is allowed 10 cm,
#: and its merges refused for the drift a 0.05 m map of the same run is forgiven.
#: (The acceptance rule's other distances -- how far a rival must lie to be
#: distinct, the slide search's steps -- still count the maps' own cells: counted
#: in 5 cm cells too, a rival slide 0.3-0.5 m along a warehouse's shelf rows no
#: longer counted, and a placement 7.5 m off was accepted; docs/bench/merge.md,
#: round 6.)
MIN_RULE_CELL = 0.05


def rule_cell(*resolutions: float) -> float:
    """Metres per cell of EvaLIM's ``d_max`` for maps of these resolutions: the
    coarsest, or :data:`MIN_RULE_CELL` if that is finer."""
    return max(max(resolutions), MIN_RULE_CELL)


class PairEvaluator:
    """EvaLIM for one pair of maps and many candidate transforms.

    Map ``a``'s side (resampling to the finer resolution, its masks) is computed
    once; each :meth:`evaluate` warps ``b`` onto a window of ``a``'s lattice that
    covers the overlap plus a ``d_max`` margin.

    Parameters
    ----------
    a, b
        The two maps. A transform passed to :meth:`evaluate` maps ``b``'s world
        frame into ``a``'s.
    d_max
        Distance threshold in cells of the coarser map, of at least
        :data:`MIN_RULE_CELL` (counted on the finer lattice, where the maps are
        compared); 0 is direct cell comparison.
    w_occ
        Weight of the occupied similarity, in [0, 1].
    min_overlap, min_overlap_fraction
        Minimum number of cells known in both maps, absolute and as a fraction of
        the smaller map's known cells; below it the score is 0.
    """

    def __init__(
        self,
        a: OccupancyGrid,
        b: OccupancyGrid,
        *,
        d_max: int = DEFAULT_D_MAX,
        w_occ: float = DEFAULT_W_OCC,
        min_overlap: int = DEFAULT_MIN_OVERLAP,
        min_overlap_fraction: float = DEFAULT_MIN_OVERLAP_FRACTION,
    ) -> None:
        if not isinstance(a, OccupancyGrid) or not isinstance(b, OccupancyGrid):
            raise MapFormatError("evalim takes two OccupancyGrid maps")
        if int(d_max) != d_max or d_max < 0:
            raise ValueError(f"d_max must be a non-negative integer, got {d_max!r}")
        if not (0.0 <= w_occ <= 1.0):
            raise ValueError(f"w_occ must lie in [0, 1], got {w_occ!r}")
        # d_max counts cells of the *coarser* map: two maps of different
        # resolutions are compared on the finer lattice, where a coarse map's wall
        # is several cells thick and its position uncertain by one coarse cell, so
        # a tolerance in fine cells would punish the coarse map for its resolution.
        # (And never cells finer than MIN_RULE_CELL: see rule_cell.)
        self.d_max = int(round(int(d_max) * rule_cell(a.resolution, b.resolution)
                               / min(a.resolution, b.resolution)))
        self.w_occ = float(w_occ)
        self.min_overlap = int(min_overlap)
        self.min_overlap_fraction = float(min_overlap_fraction)
        self.b = b
        self.resolution = min(a.resolution, b.resolution)
        if a.resolution > self.resolution * (1 + 1e-9):
            k = a.resolution / self.resolution
            lat = Lattice((math.ceil(a.shape[0] * k), math.ceil(a.shape[1] * k)),
                          self.resolution, a.origin)
            a_states = warp_array(a.states(), a.lattice, lat, Rigid2D.identity(), fill=UNKNOWN)
            a_occ, a_free = a_states == OCCUPIED, a_states == FREE
        else:
            lat = a.lattice
            a_occ, a_free = _grid_masks(a)
        self.margin = self.d_max + 1
        m = self.margin
        self.canvas = lat.sub(-m, -m, lat.rows + 2 * m, lat.cols + 2 * m)
        self._a = _Masks(_padded(a_occ, m), _padded(a_free, m), self.d_max)
        self._a_bbox = mask_bbox(self._a.known.view(bool))
        self._a_known = int(np.count_nonzero(self._a.known))
        self._set_b(b)

    def _set_b(self, b: OccupancyGrid) -> None:
        b_occ, b_free = _grid_masks(b)
        # b as one uint8 code array: warped once per transform, natively by OpenCV.
        code = b_free.view(np.uint8) * np.uint8(_CODE_FREE) + b_occ.view(np.uint8) * np.uint8(_CODE_OCC)
        self.b = b
        self._b_code = code
        self._b_bbox = mask_bbox(code != 0)
        scale = (b.resolution / self.resolution) ** 2
        self._b_known = int(np.count_nonzero(code) * scale)

    def with_b(self, b: OccupancyGrid) -> PairEvaluator:
        """This evaluator for another second map ``b`` of the first one's
        resolution relation (e.g. a part of the second map): the first map's side,
        its resampling and masks, is shared, not computed again."""
        if not isinstance(b, OccupancyGrid):
            raise MapFormatError("evalim takes two OccupancyGrid maps")
        if abs(b.resolution - self.b.resolution) > 1e-12 * self.b.resolution:
            raise ValueError("with_b needs a map of the same resolution as the evaluator's b")
        other = copy.copy(self)
        other._set_b(b)
        return other

    def _window(self, transform: Rigid2D) -> tuple[int, int, int, int] | None:
        """Canvas window (r0, c0, r1, c1) covering overlap of both known boxes + margin."""
        assert self._a_bbox is not None and self._b_bbox is not None
        br0, bc0, bh, bw = self._b_bbox
        res_b = self.b.resolution
        corners = np.array([[bc0, br0], [bc0 + bw, br0], [bc0 + bw, br0 + bh], [bc0, br0 + bh]], float)
        world_b = self.b.origin.apply(corners * res_b)
        world_a = transform.apply(world_b)
        local = self.canvas.origin.inverse().apply(world_a) / self.resolution
        c0, r0 = np.floor(local.min(axis=0)).astype(int)
        c1, r1 = np.ceil(local.max(axis=0)).astype(int)
        ar0, ac0, ah, aw = self._a_bbox
        m = self.margin
        r0, c0 = max(r0, ar0) - m, max(c0, ac0) - m
        r1, c1 = min(r1, ar0 + ah) + m, min(c1, ac0 + aw) + m
        r0, c0 = max(r0, 0), max(c0, 0)
        r1, c1 = min(r1, self.canvas.rows), min(c1, self.canvas.cols)
        if r1 - r0 <= 2 * m or c1 - c0 <= 2 * m:
            return None
        return r0, c0, r1, c1

    def evaluate(self, transform: Rigid2D) -> EvalResult:
        """Score ``transform`` (b's world frame -> a's world frame)."""
        if self._a_bbox is None or self._b_bbox is None:
            return EvalResult(0.0, 0.0, 0.0, 0, "a map has no known cells")
        win = self._window(transform)
        if win is None:
            return EvalResult(0.0, 0.0, 0.0, 0, "no overlap")
        r0, c0, r1, c1 = win
        lat = self.canvas.sub(r0, c0, r1 - r0, c1 - c0)
        b_code = warp_array(self._b_code, self.b.lattice, lat, transform, fill=0)
        bm = _Masks((b_code == _CODE_OCC).view(np.uint8), (b_code == _CODE_FREE).view(np.uint8),
                    self.d_max)
        a_occ, a_free, a_known, a_near_occ, a_near_free = self._a.window(r0, c0, r1, c1)
        overlap = _count(a_known, bm.known)
        need = max(self.min_overlap, self.min_overlap_fraction * min(self._a_known, self._b_known))
        if overlap < need:
            return EvalResult(0.0, 0.0, 0.0, overlap, f"overlap {overlap} cells < minimum {need:.0f}")
        # s_T(A vs B): cells where A is T and B known; sim where D_T(B) <= d_max.
        occ_ab, n_oab = _similarity(a_occ, bm.known, bm.near_occ)
        occ_ba, n_oba = _similarity(bm.occ, a_known, a_near_occ)
        free_ab, n_fab = _similarity(a_free, bm.known, bm.near_free)
        free_ba, n_fba = _similarity(bm.free, a_known, a_near_free)
        s_occ = 0.5 * (occ_ab + occ_ba)
        s_free = 0.5 * (free_ab + free_ba)
        score = self.w_occ * s_occ + (1.0 - self.w_occ) * s_free
        return EvalResult(float(score), float(s_occ), float(s_free), overlap,
                          compared=(n_oab, n_oba, n_fab, n_fba),
                          similar=(occ_ab * n_oab, occ_ba * n_oba, free_ab * n_fab,
                                   free_ba * n_fba))


def evalim(
    a: OccupancyGrid,
    b: OccupancyGrid,
    transform: Rigid2D,
    *,
    d_max: int = DEFAULT_D_MAX,
    w_occ: float = DEFAULT_W_OCC,
    min_overlap: int = DEFAULT_MIN_OVERLAP,
    min_overlap_fraction: float = DEFAULT_MIN_OVERLAP_FRACTION,
) -> EvalResult:
    """EvaLIM score of placing ``b`` into ``a``'s frame by ``transform``.

    See :class:`PairEvaluator` for the parameters; use it directly to score many
    transforms of one pair.
    """
    return PairEvaluator(a, b, d_max=d_max, w_occ=w_occ, min_overlap=min_overlap,
                         min_overlap_fraction=min_overlap_fraction).evaluate(transform)
