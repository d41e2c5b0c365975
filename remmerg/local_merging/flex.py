"""A placement judged part by part: EvaLIM pooled over tiles of the second map,
each tile allowed a small correction of its own.

Two robots' maps of one place are not rigid copies of each other: each robot's
odometry drifted while it mapped, so over tens of metres the true placement of one
map on the other is off by a few cells here and there, and EvaLIM, which scores a
single rigid transform, marks those cells as disagreement. A placement shifted by
the repeat of a building (a pillar bay, a shelf row) loses less of that, because it
overlaps less, and so it can score as well as the truth or better (docs/merge.md,
"What no rule on the maps can take").

:func:`flex_score` cuts ``b`` into tiles of :data:`TILE_M` metres. Each tile is
placed by the transform under test, corrected by the best of small shifts (up to
:data:`RADIUS_CELLS` cells) and turns (:data:`YAW_DEG`, about the tile's centre),
and the four similarities of EvaLIM are pooled over the tiles' cells. Drift is
absorbed where the placement is right; where it is wrong, the tiles that carry the
place's unique structure (a door, a corridor's end, a room) stay wrong, since a few
cells cannot turn one bay into the next. The acceptance rule can use it to settle
a best that a rival makes ambiguous (``AcceptRule.flex_parts``, off by default: on
the dev fleets it took right merges and once a gross-wrong one; docs/bench/merge.md
round 13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..maps.grid import UNKNOWN, OccupancyGrid
from ..maps.transform import Rigid2D
from .evalim import PairEvaluator

__all__ = ["FlexResult", "RADIUS_CELLS", "TILE_M", "YAW_DEG", "flex_score", "tiles"]

#: Side of a tile (metres): a room's wall or a few bays, small enough that the
#: drift inside it is a cell or two.
TILE_M = 4.0
#: Largest correction of a tile, in cells of ``b`` (each axis), and turn (degrees).
RADIUS_CELLS = 3
YAW_DEG = 1.0
#: A tile is scored only if at least this share of it is known.
MIN_KNOWN_SHARE = 0.2


@dataclass(frozen=True)
class FlexResult:
    """The pooled score, the cells it rests on (the tiles' overlaps) and the tiles
    that overlapped."""

    score: float
    overlap_cells: int
    tiles: int


def tiles(b: OccupancyGrid, tile_m: float = TILE_M) -> list[OccupancyGrid]:
    """``b`` cut into square tiles of ``tile_m`` metres (each a small grid of its
    own, in ``b``'s world frame), those at least :data:`MIN_KNOWN_SHARE` known."""
    st = b.states()
    n = max(2, int(round(tile_m / b.resolution)))
    out = []
    for r0 in range(0, st.shape[0], n):
        for c0 in range(0, st.shape[1], n):
            sub = st[r0:r0 + n, c0:c0 + n]
            if np.count_nonzero(sub != UNKNOWN) < MIN_KNOWN_SHARE * n * n:
                continue
            lat = b.lattice.sub(r0, c0, sub.shape[0], sub.shape[1])
            out.append(OccupancyGrid.from_states(np.ascontiguousarray(sub), b.resolution,
                                                 lat.origin))
    return out


def flex_score(evaluator: PairEvaluator, transform: Rigid2D,
               parts: list[OccupancyGrid] | None = None, *,
               radius_cells: int = RADIUS_CELLS, yaw_deg: float = YAW_DEG) -> FlexResult:
    """EvaLIM of ``transform`` (the evaluator's b placed in its a) pooled over the
    tiles of b (``parts``: :func:`tiles` of the evaluator's b, computed here when
    None), each tile with the best of the small corrections. 0 when no tile
    overlaps."""
    parts = tiles(evaluator.b) if parts is None else parts
    cell = evaluator.b.resolution
    yaws = (-yaw_deg, 0.0, yaw_deg) if yaw_deg > 0 else (0.0,)
    sim, n = np.zeros(4), np.zeros(4)
    overlap = used = 0
    for tile in parts:
        ev = evaluator.with_b(tile)
        box = tile.known_bbox()
        if box is None:
            continue
        r0, c0, h, w = box
        cx, cy = transform.apply(tile.lattice.cell_to_world(r0 + h / 2, c0 + w / 2))
        best = None
        for yaw in yaws:
            turn = (Rigid2D(cx, cy, 0.0) @ Rigid2D(0.0, 0.0, math.radians(yaw))
                    @ Rigid2D(-cx, -cy, 0.0))
            for dx in range(-radius_cells, radius_cells + 1):
                for dy in range(-radius_cells, radius_cells + 1):
                    r = ev.evaluate(Rigid2D(dx * cell, dy * cell, 0.0) @ turn @ transform)
                    if r.overlap_cells and (best is None or r.score > best.score):
                        best = r
        if best is None:
            continue
        sim += best.similar
        n += best.compared
        overlap += best.overlap_cells
        used += 1
    if not used:
        return FlexResult(0.0, 0, 0)
    s = np.divide(sim, n, out=np.zeros(4), where=n > 0)
    s_occ, s_free = 0.5 * (s[0] + s[1]), 0.5 * (s[2] + s[3])
    w_occ = evaluator.w_occ
    return FlexResult(float(w_occ * s_occ + (1.0 - w_occ) * s_free), overlap, used)
