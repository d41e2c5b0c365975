"""Hypotheses judged against a fleet's ground truth (``truth.json``).

Shared by the engine benchmark (``tools/bench merge``) and ``remmerg experiments``.
A hypothesis <A, B, T> is compared with the true transform at the centroid of B's
known cells: the displacement there in cells, and the yaw difference in degrees.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from remmerg.local_merging.evalim import MIN_RULE_CELL
from remmerg.maps.grid import UNKNOWN, OccupancyGrid
from remmerg.maps.transform import Rigid2D

__all__ = ["GROSS", "Judge", "centroid", "error", "largest_connected"]

#: Beyond this many cells or degrees a merge is wrong ("gross"), as opposed to a
#: few cells of the robots' own odometry drift.
GROSS = (20.0, 10.0)
#: Errors count cells of the right map, but never cells finer than this (metres):
#: the unit of EvaLIM's tolerance, so that "3 cells" means the same on a 0.03 m map
#: as on a 0.05 m one.
MIN_CELL = MIN_RULE_CELL


def centroid(grid: OccupancyGrid) -> np.ndarray:
    rows, cols = np.nonzero(grid.states() != UNKNOWN)
    if rows.size == 0:
        return np.zeros(2)
    return grid.lattice.cell_to_world(rows.mean(), cols.mean())


def error(t: Rigid2D, truth: Rigid2D, at: np.ndarray, res: float) -> tuple[float, float]:
    """(displacement at ``at`` in cells, yaw difference in degrees)."""
    d = float(np.linalg.norm(t.apply(at) - truth.apply(at))) / res
    return d, math.degrees(abs(math.remainder(t.yaw - truth.yaw, 2 * math.pi)))


class Judge:
    """Correctness of hypotheses against a fleet's truth."""

    def __init__(self, fleet: Any, tol_cells: float, tol_deg: float) -> None:
        self.truth = fleet.truth
        self.centre = {n: centroid(g) for n, g in fleet.maps.items()}
        self.res = {n: max(g.resolution, MIN_CELL) for n, g in fleet.maps.items()}
        self.tol = (tol_cells, tol_deg)

    def error(self, left_map: str, right_map: str, t: Rigid2D) -> tuple[float, float]:
        true = self.truth[left_map].inverse() @ self.truth[right_map]
        return error(t, true, self.centre[right_map], self.res[right_map])

    def wrong(self, left_map: str, right_map: str, t: Rigid2D, *, gross: bool = False) -> bool:
        d, a = self.error(left_map, right_map, t)
        lim = GROSS if gross else self.tol
        return d > lim[0] or a > lim[1]


def largest_connected(names: list[str], right_links: list[tuple[str, str]]) -> int:
    """Largest set of ``names`` connected by ``right_links``: e.g. maps joined through
    hypotheses that are not gross-wrong (each links its two sides' leftmost maps,
    whose frames its transform relates)."""
    parent = {n: n for n in names}

    def find(n: str) -> str:
        while parent[n] != n:
            n = parent[n]
        return n

    for a, b in right_links:
        parent[find(a)] = find(b)
    sizes: dict[str, int] = {}
    for n in names:
        sizes[find(n)] = sizes.get(find(n), 0) + 1
    return max(sizes.values()) if sizes else 0


