"""Pair views: two maps rasterised on lattices of one resolution, for the
image-based local mergers (:mod:`.features`, :mod:`.correlation`, :mod:`.auto`).

:func:`map_view` crops a map to its known cells (plus a margin) at a given
resolution, with its lattice; :func:`pair_views` does so for a pair at the finer
of the two resolutions; :func:`world_transform` turns a pixel transform between
two views back into a world transform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, mask_bbox, warp_array
from ..maps.transform import Rigid2D

__all__ = ["MapView", "block_any", "map_view", "pair_views", "pool_view", "world_transform"]


@dataclass(frozen=True, slots=True)
class MapView:
    """A map's tri-state cells cropped to its known area (plus a margin) at one resolution."""

    states: NDArray[np.int8]
    lattice: Lattice

    def pixel_to_world(self) -> NDArray[np.float64]:
        """3x3 matrix from pixel coordinates (x = col, y = row) to the map's world frame."""
        return self.lattice.pixel_to_world_matrix()


def map_view(grid: OccupancyGrid, resolution: float, pad: int = 8) -> MapView | None:
    """``grid`` at ``resolution`` (nearest cell), cropped to its known cells plus ``pad``.

    Returns None when the map has no known cell.
    """
    states, lat = grid.states(), grid.lattice
    if grid.resolution > resolution * (1 + 1e-9):
        k = grid.resolution / resolution
        finer = Lattice((math.ceil(lat.rows * k), math.ceil(lat.cols * k)), resolution, grid.origin)
        states = warp_array(states, lat, finer, Rigid2D.identity(), fill=UNKNOWN)
        lat = finer
    bb = mask_bbox(states != UNKNOWN)
    if bb is None:
        return None
    r0, c0, h, w = bb
    sub = lat.sub(r0 - pad, c0 - pad, h + 2 * pad, w + 2 * pad)
    return MapView(warp_array(states, lat, sub, Rigid2D.identity(), fill=UNKNOWN), sub)


def pair_views(a: OccupancyGrid, b: OccupancyGrid) -> tuple[MapView, MapView] | None:
    """Both maps at the finer of their resolutions (:func:`map_view`); None when
    either has no known cell."""
    res = min(a.resolution, b.resolution)
    va, vb = map_view(a, res), map_view(b, res)
    return None if va is None or vb is None else (va, vb)


def block_any(mask: NDArray[np.bool_], f: int) -> NDArray[np.bool_]:
    """``any()`` over the f x f blocks of a mask whose sides are multiples of ``f``.

    The same as ``mask.reshape(h // f, f, w // f, f).any(axis=(1, 3))``, as ORs of
    strided slices (numpy's reduction over two inner axes is ~10x slower).
    """
    cols = mask[:, 0::f].copy()
    for k in range(1, f):
        cols |= mask[:, k::f]
    out = cols[0::f].copy()
    for k in range(1, f):
        out |= cols[k::f]
    return out


def pool_view(view: MapView, f: int) -> MapView:
    """``view`` f times coarser: a cell is occupied if any of its f x f cells is, else
    free if any is free, else unknown (thin walls survive)."""
    if f <= 1:
        return view
    h, w = view.states.shape
    hp, wp = -(-h // f) * f, -(-w // f) * f
    padded = np.full((hp, wp), UNKNOWN, np.int8)
    padded[:h, :w] = view.states
    out = np.full((hp // f, wp // f), UNKNOWN, np.int8)
    out[block_any(padded == FREE, f)] = FREE
    out[block_any(padded == OCCUPIED, f)] = OCCUPIED
    lat = Lattice(out.shape, view.lattice.resolution * f, view.lattice.origin)
    return MapView(out, lat)


def world_transform(view_a: MapView, view_b: MapView, pixel: NDArray[np.float64]) -> Rigid2D:
    """The world transform (b -> a) of a rigid pixel transform (b pixels -> a pixels, 3x3)."""
    m = view_a.pixel_to_world() @ pixel @ np.linalg.inv(view_b.pixel_to_world())
    return Rigid2D.from_matrix(m)

