"""The Hough merger's fast internals agree with the plain computations they replace."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from remmerg.local_merging.hough import HoughMerger, HoughParams, _Search, projection_offsets
from remmerg.local_merging.hough_grids import (
    SIM,
    CellTable,
    MapView,
    WallField,
    agreement_tables,
    chamfer_table,
    split_counts,
)
from remmerg.local_merging.hough_spectra import Projection
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_grid
from remmerg.maps.transform import Rigid2D


def _brute_sums(values: np.ndarray, lat: Lattice, pts: np.ndarray, poses: np.ndarray) -> np.ndarray:
    out = []
    for x, y, yaw in poses:
        rc = lat.world_to_cell(Rigid2D(x, y, yaw).apply(pts))
        ok = lat.contains(rc)
        out.append(float(values[rc[ok, 0], rc[ok, 1]].sum()))
    return np.array(out)


def test_cell_table_sums_match_a_point_by_point_lookup():
    rng = np.random.default_rng(3)
    values = rng.random((60, 90)).astype(np.float32)
    lat = Lattice((60, 90), 0.05, Rigid2D(1.0, -2.0, 0.4))
    # Points inside and well outside the lattice, off the cell centres.
    rc = np.stack([rng.uniform(-20, 80, 500), rng.uniform(-20, 110, 500)], axis=1)
    pts = lat.cell_to_world(rc[:, 0], rc[:, 1]).reshape(-1, 2)
    poses = np.c_[rng.normal(0, 0.5, (150, 2)), rng.normal(0, 0.2, 150)]
    got = CellTable(values, lat).sums(pts, poses)
    want = _brute_sums(values, lat, pts, poses)
    # float32 pixel coordinates: a point may fall on the other side of a cell edge.
    assert np.abs(got - want).max() <= 2.0
    assert np.abs(got - want).mean() < 0.05


def test_cell_table_sums_of_nothing_are_zero():
    t = CellTable(np.ones((4, 4)), Lattice((4, 4), 1.0))
    assert t.sums(np.zeros((0, 2)), np.zeros((3, 3))).tolist() == [0.0, 0.0, 0.0]
    assert t.sums(np.zeros((5, 2)), np.zeros((0, 3))).shape == (0,)


def _walls_view(rng: np.random.Generator) -> MapView:
    occ = np.zeros((80, 100), bool)
    occ[10, 5:90] = occ[70, 5:90] = occ[10:71, 5] = occ[10:71, 89] = True
    occ[30:50, 40] = occ[50, 40:70] = True
    occ[rng.integers(0, 80, 40), rng.integers(0, 100, 40)] = True
    free = np.zeros_like(occ)
    free[11:70, 6:89] = True
    free &= ~occ
    lat = Lattice(occ.shape, 0.05)
    return MapView(lat, lat, occ, occ, free)


def _best_offset(field: WallField, corr: np.ndarray, lo: np.ndarray) -> np.ndarray:
    return field.peak_offsets(corr, lo, 1)[0]


def test_twin_correlation_equals_correlating_the_half_turn():
    rng = np.random.default_rng(5)
    va = _walls_view(rng)
    pb = Rigid2D(0.0, 0.0, 0.3).apply(va.pocc_pts[::2])
    field = WallField(va, pb, 160)
    (c0, lo0), twin = field.correlate_twins(pb)
    assert twin is not None
    c1, lo1 = twin
    # The twin is exactly the correlation of -pb rasterised from the twin's origin (nudged
    # inwards: b's extreme points lie exactly on a cell edge there) ...
    img = field._raster(-pb, lo1 + 1e-6 * field.cell).astype(np.float32)
    assert img.sum() == field._raster(pb, lo0).sum()
    direct = cv2.idft(cv2.mulSpectrums(field.dft, cv2.dft(img), 0, conjB=True),
                      flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)
    assert np.abs(c1 - direct).max() < 1e-3 * np.abs(direct).max() + 1e-3, np.abs(c1 - direct).max()
    # The first of the twins is the plain correlation.
    plain, lo_p = field.correlate(pb)
    assert np.array_equal(c0, plain) and np.array_equal(lo0, lo_p)
    # Only the wanted twin is computed.
    first, second = field.correlate_twins(pb, (False, True))
    assert first is None and second is not None and np.array_equal(second[0], c1)


def test_twin_offset_puts_the_half_turned_walls_back():
    rng = np.random.default_rng(7)
    va = _walls_view(rng)
    truth = Rigid2D(0.8, -0.3, math.pi + 0.2)
    # b's points are a's walls seen from another frame: truth maps them back onto a.
    pts_b = truth.inverse().apply(va.pocc_pts)
    field = WallField(va, pts_b, 200)
    # Rotated by the non-flipped part of the turn, the half-turn twin is the truth.
    pb = Rigid2D(0.0, 0.0, truth.yaw - math.pi).apply(pts_b)
    _, twin = field.correlate_twins(pb)
    assert twin is not None
    t = _best_offset(field, *twin)
    assert np.hypot(*(t - np.array([truth.x, truth.y]))) <= 1.5 * field.cell


def test_chamfer_table_equals_the_distance_transform_formula():
    rng = np.random.default_rng(11)
    occ = np.zeros((120, 150), bool)
    occ[rng.integers(0, 120, 60), rng.integers(0, 150, 60)] = True
    occ[40, 10:140] = occ[5:100, 75] = True
    occ[0, :] = occ[:, -1] = True  # walls on the edges too
    lat = Lattice(occ.shape, 0.05)
    view = MapView(lat, lat, occ, occ, ~occ)
    d = cv2.distanceTransform((~occ).view(np.uint8), cv2.DIST_L2, 5)
    for falloff in (2.5, 1.7, 3.5):
        want = np.pad(np.maximum(0.0, 1.0 - d / falloff).astype(np.float32), 1).ravel()
        got = chamfer_table(view, falloff)
        assert (got.rows, got.cols) == occ.shape
        assert np.array_equal(got.values(), want)


def _room(res: float = 0.05) -> OccupancyGrid:
    """An 8 x 6 m floor: outer walls, two inner walls with doors, two boxes."""
    s = np.full((140, 180), UNKNOWN, np.int8)
    s[10:130, 10:170] = FREE
    s[10, 10:170] = s[129, 10:170] = s[10:130, 10] = s[10:130, 169] = OCCUPIED
    s[10:70, 80] = s[90:130, 80] = OCCUPIED
    s[70, 80:140] = s[70, 155:170] = OCCUPIED
    s[30:40, 30:45] = s[100:108, 120:150] = OCCUPIED
    return OccupancyGrid.from_states(s, res)


def _pair(yaw_deg: float) -> tuple[OccupancyGrid, OccupancyGrid, Rigid2D]:
    a = _room()
    truth = Rigid2D(1.2, -0.7, math.radians(yaw_deg))
    # b: the same floor seen from a frame B (p_A = truth p_B), on its own lattice.
    lat_b = Lattice((200, 200), 0.05, truth.inverse() @ Rigid2D(-1.0, -1.0, 0.0))
    return a, warp_grid(a, truth.inverse(), lat_b), truth


def _search(a: OccupancyGrid, b: OccupancyGrid, **kw: float) -> tuple[_Search, WallField]:
    search = _Search(a, b, HoughParams(**kw))  # type: ignore[arg-type]
    return search, WallField(search.va, search.vb.pocc_pts, search.params.correlation_cells)


@pytest.mark.parametrize("off_deg", [0.0, 1.4, -1.6])
def test_turn_search_climbs_to_the_best_step(off_deg):
    a, b, truth = _pair(33.0)
    search, field = _search(a, b, turn_search_ratio=0.0)
    yaw0 = truth.yaw + math.radians(off_deg)
    centre = search._turn_step(field, yaw0, (True, True))
    turns = search._best_turns(field, yaw0, centre, (True, True))
    assert [round(math.degrees(t[1] - turns[0][1]), 6) for t in turns] == [0.0, 180.0]
    # Every step, tried exhaustively: the climb ends on the best one here.
    steps = [search._turn_step(field, yaw0 + math.radians(d), (True, True)) for d in (-2, -1, 0, 1, 2)]
    for k in (0, 1):
        peaks = [s[k][0] for s in steps]
        assert turns[k][0] == max(peaks)
    # The true turn's step lies within half a step of the truth.
    assert abs(math.degrees(turns[0][1] - truth.yaw)) <= 0.5 + 1e-9


def test_turns_below_the_ratio_are_not_climbed():
    a, b, truth = _pair(33.0)
    search, field = _search(a, b)
    yaw0 = truth.yaw + math.radians(1.4)
    centre = search._turn_step(field, yaw0, (True, True))
    turns = search._best_turns(field, yaw0, centre, (False, False))
    assert [t[1] for t in turns] == [yaw0, yaw0 + math.pi]
    assert [t[0] for t in turns] == [c[0] for c in centre if c is not None]


def test_merger_finds_the_pair_used_above():
    a, b, truth = _pair(33.0)
    result = HoughMerger().propose(a, b)
    assert result and result.best is not None
    d, ang = result.best.transform.distance(truth)
    assert d <= 2 * a.resolution and math.degrees(ang) <= 1.0


def test_agreement_tables_pack_known_and_agreeing_counts():
    rng = np.random.default_rng(13)
    occ = rng.random((50, 70)) < 0.1
    free = (rng.random((50, 70)) < 0.6) & ~occ
    lat = Lattice(occ.shape, 0.1)
    view = MapView(lat, lat, occ, occ, free)
    known = occ | free
    for table, mask in zip(agreement_tables(view), (occ, free), strict=True):
        near = cv2.dilate(mask.view(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        want = np.pad((known + SIM * (known & near)).astype(np.float32), 1).ravel()
        assert np.array_equal(table.values(), want)
        # Summed at points, the two counts come apart again.
        pts = lat.cell_to_world(*np.nonzero(np.ones_like(occ))).reshape(-1, 2)
        agree, seen = split_counts(table.sums(pts, np.zeros((1, 3))))
        assert seen[0] == known.sum() and agree[0] == (known & near).sum()


def test_a_reused_projection_gives_the_offsets_of_fresh_ones():
    rng = np.random.default_rng(17)
    sa = np.concatenate([rng.normal(2.0, 0.02, 300), rng.normal(5.5, 0.02, 200), rng.uniform(0, 8, 300)])
    ref = Projection(sa, 0.05, highpass=21)
    for shift, span in ((1.3, 4.0), (-0.7, 6.5), (2.2, 2.5), (1.3, 4.0)):
        sb = np.concatenate([rng.normal(2.0 - shift, 0.02, 200), rng.uniform(-shift, span - shift, 200)])
        got = ref.offsets(sb, peaks=4)
        assert got == projection_offsets(sa, sb, 0.05, peaks=4, highpass=21)
        assert min(abs(t - shift) for t in got) <= 0.05
