"""Pose refinement shared by the local mergers and the acceptance rule.

:func:`refine` hill-climbs one transform on its EvaLIM score; :class:`WallIcp`
fits one map's walls onto the other's (ICP on wall cells of two pair views);
:func:`polish` refines the candidates just below the threshold, the only ones
whose merge decision a refinement can change.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from ..maps.grid import OCCUPIED
from ..maps.transform import Rigid2D
from .evalim import EvalResult
from .local_merger import Candidate
from .views import MapView

__all__ = ["MIN_POINTS", "WallIcp", "kabsch", "polish", "refine"]

#: Fewest point pairs a rigid fit is tried on: wall ICP's matched wall cells, and the
#: features merger's keypoints per map.
MIN_POINTS = 8


def refine(evaluate: Callable[[Rigid2D], EvalResult], start: Rigid2D, cell: float,
           *, steps: tuple[tuple[float, float], ...] = ((2.0, 1.0), (1.0, 0.5), (0.5, 0.25)),
           max_moves: int = 6) -> tuple[Rigid2D, EvalResult]:
    """Hill-climb ``start`` on the EvaLIM score.

    Parameters
    ----------
    evaluate
        EvaLIM of one transform (e.g. ``PairEvaluator.evaluate``).
    start
        Initial transform.
    cell
        Metres per cell of the evaluation.
    steps
        (cells, degrees) step pairs, coarse to fine; at each, up to ``max_moves``
        moves to the best of the six neighbours (x, y, yaw, each +/- one step).

    Returns
    -------
    tuple
        The best transform found and its evaluation.
    """
    best, res = start, evaluate(start)
    for d_cells, d_deg in steps:
        d, a = d_cells * cell, math.radians(d_deg)
        for _ in range(max_moves):
            moves = [Rigid2D(best.x + dx, best.y + dy, best.yaw + dyaw)
                     for dx, dy, dyaw in ((d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0),
                                          (0, 0, a), (0, 0, -a))]
            scored = [(evaluate(m), m) for m in moves]
            top, t = max(scored, key=lambda s: s[0].score)
            if top.score <= res.score:
                break
            best, res = t, top
    return best, res


class WallIcp:
    """Point-to-point ICP of b's wall cells onto a's nearest wall cells (one pair).

    Feature and correlation estimates are good to a few cells; EvaLIM is flat
    within about d_max cells, so it cannot sharpen them. ICP on all wall cells
    fixes yaw and translation to a fraction of a cell.
    """

    def __init__(self, va: MapView, vb: MapView, max_points: int = 8000) -> None:
        occ_a = va.states == OCCUPIED
        dist, labels = cv2.distanceTransformWithLabels(
            np.where(occ_a, 0, 1).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        rows, cols = np.nonzero(occ_a)
        lut = np.zeros((int(labels.max()) + 1, 2), np.float64)
        lut[np.asarray(labels, np.int64)[rows, cols]] = np.stack([cols, rows], axis=1)
        self.dist, self.labels, self.lut = dist, labels, lut
        self.to_a = np.linalg.inv(va.pixel_to_world())
        rb, cb = np.nonzero(vb.states == OCCUPIED)
        if rb.size > max_points:  # an even subsample fits as well, at a fraction of the cost
            keep = np.linspace(0, rb.size - 1, max_points).astype(np.int64)
            rb, cb = rb[keep], cb[keep]
        mb = vb.pixel_to_world()
        self.wb = np.stack([cb.astype(np.float64), rb.astype(np.float64)], axis=1) \
            @ mb[:2, :2].T + mb[:2, 2]
        self.ok = rows.size >= MIN_POINTS and rb.size >= MIN_POINTS

    def refine(self, t: Rigid2D, *, iterations: int = 8,
               gates: tuple[float, ...] = (4.0, 3.0, 2.0, 1.5)) -> Rigid2D:
        """``t`` (b -> a, world) moved so b's walls fit a's; unchanged if too few pairs."""
        if not self.ok:
            return t
        h, w = self.dist.shape
        for i in range(iterations):
            gate = gates[min(i, len(gates) - 1)]
            m = self.to_a @ t.matrix()
            p = self.wb @ m[:2, :2].T + m[:2, 2]  # b's walls in a's pixels
            ix = np.rint(p).astype(np.int64)
            inside = (ix[:, 0] >= 0) & (ix[:, 0] < w) & (ix[:, 1] >= 0) & (ix[:, 1] < h)
            p, ix = p[inside], ix[inside]
            near = self.dist[ix[:, 1], ix[:, 0]] <= gate
            if near.sum() < MIN_POINTS:
                return t
            q = self.lut[self.labels[ix[near, 1], ix[near, 0]]]
            delta = kabsch(q, p[near])  # a pixels -> a pixels
            t = Rigid2D.from_matrix(np.linalg.inv(self.to_a) @ delta @ self.to_a @ t.matrix())
            if abs(math.atan2(delta[1, 0], delta[0, 0])) < 1e-4 and np.hypot(*delta[:2, 2]) < 0.02:
                break
        return t


def polish(cands: list[Candidate], evaluate: Callable[[Rigid2D], EvalResult], cell: float,
           threshold: float, *, margin: float = 0.03, most: int = 2) -> list[Candidate]:
    """EvaLIM hill-climb (1 cell / 0.5 deg, then half) of the best ``most`` candidates
    scoring just below ``threshold`` (within ``margin``): only there can a polish
    change the merge decision, so the others are left as they are (cost)."""
    out = sorted(cands, key=lambda c: -c.score)
    if out and out[0].score >= threshold:
        return out  # already accepted: a polish could not change the decision
    near = [i for i, c in enumerate(out) if threshold - margin <= c.score < threshold][:most]
    for i in near:
        t, r = refine(evaluate, out[i].transform, cell, steps=((1.0, 0.5), (0.5, 0.25)),
                      max_moves=3)
        if r.score > out[i].score:
            out[i] = Candidate.scored(t, r, out[i].merger)
    return out


def kabsch(pa: NDArray[np.float64], pb: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares rigid 3x3 transform taking points pb onto pa."""
    ca, cb = pa.mean(axis=0), pb.mean(axis=0)
    qa, qb = pa - ca, pb - cb
    theta = math.atan2(float(np.sum(qb[:, 0] * qa[:, 1] - qb[:, 1] * qa[:, 0])),
                       float(np.sum(qb[:, 0] * qa[:, 0] + qb[:, 1] * qa[:, 1])))
    c, s = math.cos(theta), math.sin(theta)
    t = ca - np.array([[c, -s], [s, c]]) @ cb
    return np.array([[c, -s, t[0]], [s, c, t[1]], [0.0, 0.0, 1.0]])
