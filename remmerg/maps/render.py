"""Global maps from the hypothesis tree and the local maps (thesis 3.4).

No global map is ever stored: a root's map is rebuilt by placing each of its
local maps with the composed transforms and adding their log-odds on one canvas
(independent evidence adds in log-odds). Maps read from tri-state files already
carry nominal log-odds (see :data:`remmerg.maps.grid.LOGODDS_OCCUPIED`), so an occupied
and a free observation of the same cell cancel to unknown.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import MapFormatError
from .grid import Lattice, OccupancyGrid, warp_array
from .transform import Rigid2D

__all__ = ["canvas_for", "render_global", "render_roots", "summary_poses"]


def canvas_for(maps: Mapping[str, OccupancyGrid], poses: Mapping[str, Rigid2D],
               resolution: float) -> Lattice:
    """An axis-aligned lattice (in the common frame) covering every placed map.

    Its cells line up with the first map's cells when that map is placed without
    rotation, so rendering a map at its own pose copies its cells exactly.
    """
    corners = [poses[k].apply(g.lattice.corners_world()) for k, g in maps.items()]
    pts = np.concatenate(corners)
    first = next(iter(maps))
    placed_origin = poses[first] @ maps[first].origin
    ref = np.zeros(2)
    if abs(math.remainder(placed_origin.yaw, math.pi / 2)) < 1e-9:
        ref = np.array([placed_origin.x, placed_origin.y])
    lo = ref + np.floor((pts.min(axis=0) - ref) / resolution + 1e-6) * resolution
    hi = pts.max(axis=0)
    cols = max(1, math.ceil((hi[0] - lo[0]) / resolution - 1e-6))
    rows = max(1, math.ceil((hi[1] - lo[1]) / resolution - 1e-6))
    return Lattice((rows, cols), resolution, Rigid2D(float(lo[0]), float(lo[1]), 0.0))


#: Largest canvas :func:`render_global` allocates (float32 cells: 1 GiB).
MAX_CANVAS_CELLS = 1 << 28


def render_global(maps: Mapping[str, OccupancyGrid], poses: Mapping[str, Rigid2D], *,
                  resolution: float | None = None,
                  max_cells: int = MAX_CANVAS_CELLS) -> OccupancyGrid:
    """Fuse ``maps`` placed by ``poses`` into one grid.

    Parameters
    ----------
    maps
        Local maps by id.
    poses
        For each map, the transform from its world frame into the common frame
        (maps without a pose are left out; a pose without a map is ignored).
    resolution
        Cell size of the result; default the finest of the maps.
    max_cells
        A canvas larger than this (a wild pose) raises ``MapFormatError`` instead of
        exhausting memory.

    Returns
    -------
    OccupancyGrid
        Summed log-odds on an axis-aligned canvas covering every placed map,
        with the thresholds of the first map.
    """
    placed = {k: g for k, g in maps.items() if k in poses}
    if not placed:
        raise MapFormatError("render_global needs at least one map with a pose")
    res = float(resolution) if resolution is not None else min(g.resolution for g in placed.values())
    lat = canvas_for(placed, poses, res)
    if lat.rows * lat.cols > max_cells:
        raise MapFormatError(f"global map of {lat.cols} x {lat.rows} cells exceeds {max_cells} "
                             "cells: a pose places a map implausibly far away")
    total = np.zeros(lat.shape, np.float32)
    for k, g in placed.items():
        _add_placed(total, g, poses[k], lat)
    first = next(iter(placed.values()))
    return OccupancyGrid(total, res, lat.origin, occupied_thresh=first.occupied_thresh,
                         free_thresh=first.free_thresh)


def _add_placed(total: np.ndarray, grid: OccupancyGrid, pose: Rigid2D, lat: Lattice) -> None:
    """Add ``grid``'s log-odds to ``total`` (on ``lat``), warping only its footprint."""
    corners = pose.apply(grid.lattice.corners_world())
    local = lat.origin.inverse().apply(corners) / lat.resolution
    c0, r0 = np.floor(local.min(axis=0)).astype(int) - 1
    c1, r1 = np.ceil(local.max(axis=0)).astype(int) + 1
    r0, c0 = max(int(r0), 0), max(int(c0), 0)
    r1, c1 = min(int(r1), lat.rows), min(int(c1), lat.cols)
    if r1 > r0 and c1 > c0:
        sub = lat.sub(r0, c0, r1 - r0, c1 - c0)
        total[r0:r1, c0:c1] += warp_array(grid.logodds, grid.lattice, sub, pose, fill=0.0)


def summary_poses(summary: Mapping[str, Any]) -> dict[str, dict[str, Rigid2D]]:
    """``{root: {map_id: pose in the root's frame}}`` from an engine summary."""
    out: dict[str, dict[str, Rigid2D]] = {}
    for mid, p in summary["maps"].items():
        out.setdefault(str(p["root"]), {})[str(mid)] = Rigid2D(p["x"], p["y"], p["yaw"])
    return out


def render_roots(summary: Mapping[str, Any], maps: Mapping[str, OccupancyGrid], *,
                 resolution: float | None = None) -> dict[str, OccupancyGrid]:
    """The global map of every root of ``summary`` (the ``remmerg merge`` JSON).

    Roots none of whose maps are in ``maps`` are skipped; a root whose maps are
    partly missing is rendered from those present.
    """
    out = {}
    for root, poses in summary_poses(summary).items():
        present = {k: maps[k] for k in poses if k in maps}
        if present:
            out[root] = render_global(present, poses, resolution=resolution)
    return out
