"""The Hough-spectrum local merger on synthetic floor plans with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from remmerg.errors import MapFormatError
from remmerg.local_merging.hough import (
    HoughMerger,
    HoughParams,
    hough_spectrum,
    line_structure,
    projection_offsets,
    rotation_candidates,
)
from remmerg.local_merging.local_merger import MergeOptions, get_merger
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid
from remmerg.maps.transform import Rigid2D

# -- synthetic floor plans ---------------------------------------------------
# A plan is drawn in metres: walls are segments with a thickness, furniture is
# boxes; every cell is sampled at its centre, so any resolution, origin and
# transform can be rendered exactly.

WALL = 0.12
#: An office floor, 10 x 7 m: two rooms and a corridor, doors, a few boxes.
OFFICE = {
    "outline": (0.0, 0.0, 10.0, 7.0),
    "walls": [((0, 0), (10, 0)), ((10, 0), (10, 7)), ((10, 7), (0, 7)), ((0, 7), (0, 0)),
              ((6, 0), (6, 2)), ((6, 3), (6, 7)), ((6, 4), (8, 4)), ((9, 4), (10, 4)),
              ((2, 4.5), (2, 7)), ((0, 2.5), (3.5, 2.5))],
    "boxes": [(1.0, 5.2, 0.6, 0.9), (7.0, 1.0, 1.2, 0.5), (8.6, 5.5, 0.5, 0.5), (4.2, 0.6, 0.4, 0.4)],
}
#: A square room 6 x 6 m: its walls look the same after 90 and 180 degree turns;
#: only a door and a box tell the turns apart.
SQUARE = {
    "outline": (0.0, 0.0, 6.0, 6.0),
    "walls": [((0, 0), (6, 0)), ((6, 0), (6, 6)), ((6, 6), (0, 6)), ((0, 6), (0, 2.5)),
              ((0, 1.5), (0, 0))],
    "boxes": [(4.4, 4.6, 0.8, 0.8)],
}


def _segment_distance(p: np.ndarray, a: tuple, b: tuple) -> np.ndarray:
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    ab = b_ - a_
    t = np.clip(((p - a_) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a_ + t[..., None] * ab), axis=-1)


def plan_states(plan: dict, pts: np.ndarray, region: tuple | None = None) -> np.ndarray:
    """Tri-state of world points (..., 2) of a plan; unknown outside ``region``."""
    x0, y0, x1, y1 = plan["outline"]
    x, y = pts[..., 0], pts[..., 1]
    out = np.full(pts.shape[:-1], UNKNOWN, np.int8)
    out[(x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)] = FREE
    for a, b in plan["walls"]:
        out[_segment_distance(pts, a, b) <= WALL / 2] = OCCUPIED
    for bx, by, w, h in plan["boxes"]:
        out[(x >= bx) & (x <= bx + w) & (y >= by) & (y <= by + h)] = OCCUPIED
    if region is not None:
        rx0, ry0, rx1, ry1 = region
        out[~((x >= rx0) & (x <= rx1) & (y >= ry0) & (y <= ry1))] = UNKNOWN
    return out


def render(plan: dict, lattice: Lattice, to_plan: Rigid2D | None = None,
           region: tuple | None = None) -> OccupancyGrid:
    """A map on ``lattice`` (its own world frame); ``to_plan`` maps that frame into the plan's."""
    to_plan = to_plan or Rigid2D.identity()
    rr, cc = np.mgrid[0:lattice.rows, 0:lattice.cols]
    pts = to_plan.apply(lattice.cell_to_world(rr, cc).reshape(-1, 2)).reshape(lattice.rows, lattice.cols, 2)
    return OccupancyGrid.from_states(plan_states(plan, pts, region), lattice.resolution, lattice.origin)


def plan_map(plan: dict, res: float = 0.05, margin: float = 0.5, region: tuple | None = None,
             origin_yaw: float = 0.0) -> OccupancyGrid:
    """The plan seen in its own frame, on a lattice covering it (origin may have yaw)."""
    x0, y0, x1, y1 = plan["outline"]
    size = max(x1 - x0, y1 - y0) + 2 * margin
    n = math.ceil(size * (1.5 if origin_yaw else 1.0) / res)
    if origin_yaw:
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        corner = centre - Rigid2D(0, 0, origin_yaw).apply(np.array([n * res / 2, n * res / 2]))
        origin = Rigid2D(corner[0], corner[1], origin_yaw)
    else:
        origin = Rigid2D(x0 - margin, y0 - margin, 0.0)
    return render(plan, Lattice((n, n), res, origin), region=region)


def moved_map(plan: dict, truth: Rigid2D, *, res: float = 0.05, region: tuple | None = None,
              origin_yaw: float = 0.0) -> OccupancyGrid:
    """The plan seen from a frame B with ``p_plan = truth p_B`` (so truth maps B into A)."""
    x0, y0, x1, y1 = region or plan["outline"]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    in_b = truth.inverse().apply(corners)
    lo = in_b.min(axis=0) - 0.6
    span = in_b.max(axis=0) + 0.6 - lo
    if origin_yaw:
        rot = Rigid2D(0, 0, origin_yaw)
        c = in_b.mean(axis=0)
        half = float(np.max(span)) * 0.75
        corner = c - rot.apply(np.array([half, half]))
        lat = Lattice((math.ceil(2 * half / res),) * 2, res, Rigid2D(corner[0], corner[1], origin_yaw))
    else:
        lat = Lattice((math.ceil(span[1] / res), math.ceil(span[0] / res)), res,
                      Rigid2D(lo[0], lo[1], 0.0))
    return render(plan, lat, truth, region)


def error(a: OccupancyGrid, b: OccupancyGrid, est: Rigid2D, truth: Rigid2D) -> tuple[float, float]:
    """(displacement of b's known centre in cells of the coarser map, yaw error in degrees)."""
    r, c = np.nonzero(b.states() != UNKNOWN)
    centre = b.lattice.cell_to_world(r.mean(), c.mean())
    d = float(np.hypot(*(est.apply(centre) - truth.apply(centre))))
    return d / max(a.resolution, b.resolution), math.degrees(est.distance(truth)[1])


def assert_found(a, b, truth, result, *, cells=1.0, degrees=1.0):
    assert result, result.reason
    d, ang = error(a, b, result.best.transform, truth)
    assert d <= cells and ang <= degrees, (d, ang, result.best, truth)
    assert result.best.score >= 0.95


# -- the building blocks -----------------------------------------------------

def test_spectrum_of_a_line_peaks_at_its_normal():
    t = np.linspace(0, 8, 400)
    angle = math.radians(30)
    pts = np.stack([t * math.cos(angle), t * math.sin(angle)], axis=1)
    hs = hough_spectrum(pts, 0.05, 360)
    normal = (angle + math.pi / 2) % math.pi
    assert abs(np.argmax(hs) * 0.5 - math.degrees(normal)) <= 0.5
    assert hs.max() == pytest.approx(1.0)


def test_spectrum_is_translation_invariant_and_rotation_shifts_it():
    a = plan_map(OFFICE)
    pts = a.lattice.cell_to_world(*np.nonzero(a.states() == OCCUPIED))
    hs = hough_spectrum(pts, 0.05, 180, highpass=11)
    moved = Rigid2D(3.0, -2.0, math.radians(40)).apply(pts)
    hs_m = hough_spectrum(moved, 0.05, 180, highpass=11)
    rots = rotation_candidates(hs_m, hs)
    assert abs(math.degrees(rots[0][0]) - 40.0) <= 1.0


def test_projection_offsets_find_a_shift():
    rng = np.random.default_rng(3)
    walls = np.repeat(rng.uniform(0, 20, 12), 30) + rng.normal(0, 0.01, 360)
    found = projection_offsets(walls + 1.37, walls, 0.05, peaks=3, highpass=11)
    assert abs(found[0] - 1.37) <= 0.05


def test_line_structure_tells_walls_from_clutter():
    a = plan_map(OFFICE)
    pts = a.lattice.cell_to_world(*np.nonzero(a.states() == OCCUPIED))
    rng = np.random.default_rng(0)
    clutter = rng.uniform(0, 10, (len(pts), 2))
    walls = line_structure(hough_spectrum(pts, 0.05, highpass=11))
    noise = line_structure(hough_spectrum(clutter, 0.05, highpass=11))
    assert walls > HoughParams().min_line_structure > noise


# -- the merger --------------------------------------------------------------

def test_registered_as_hough():
    assert isinstance(get_merger("hough"), HoughMerger)


@pytest.mark.parametrize("yaw_deg, x, y", [(0.0, 0.0, 0.0), (23.0, 1.7, -0.9),
                                           (-117.0, -4.2, 6.1), (90.0, 2.0, 3.0),
                                           (180.0, -1.3, 0.4)])
def test_recovers_rotation_and_shift(yaw_deg, x, y):
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7))
    truth = Rigid2D(x, y, math.radians(yaw_deg))
    b = moved_map(OFFICE, truth, region=(3, 0, 10, 7))
    assert_found(a, b, truth, HoughMerger().propose(a, b))


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0, -90.0])
def test_symmetric_room_turns_resolved_by_evalim(yaw_deg):
    a = plan_map(SQUARE)
    truth = Rigid2D(0.8, -0.5, math.radians(yaw_deg + 0.3))
    b = moved_map(SQUARE, truth)
    result = HoughMerger().propose(a, b)
    assert_found(a, b, truth, result)
    # The other turns, that fit the walls as well, were candidates and lost.
    assert len(result.candidates) > 1
    assert result.candidates[1].score < result.best.score


def test_different_resolutions():
    a = plan_map(OFFICE, res=0.05, region=(0, 0, 7.5, 7))
    truth = Rigid2D(-2.0, 1.0, math.radians(61.0))
    b = moved_map(OFFICE, truth, res=0.08, region=(3, 0, 10, 7))
    assert_found(a, b, truth, HoughMerger().propose(a, b))
    # And the other way round: the coarse map as a.
    back = HoughMerger().propose(b, a)
    assert_found(b, a, truth.inverse(), back)


def test_origins_with_yaw():
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7), origin_yaw=math.radians(17))
    truth = Rigid2D(1.0, 2.0, math.radians(-33.0))
    b = moved_map(OFFICE, truth, region=(3, 0, 10, 7), origin_yaw=math.radians(-71))
    assert_found(a, b, truth, HoughMerger().propose(a, b))


def test_logodds_maps_with_graded_cells():
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7))
    truth = Rigid2D(0.5, 0.5, math.radians(12.0))
    b = moved_map(OFFICE, truth, region=(3, 0, 10, 7))
    rng = np.random.default_rng(1)
    # Live maps: varied confidence, some weak cells below the thresholds.
    lo = b.logodds * rng.uniform(0.3, 1.5, b.shape).astype(np.float32)
    b = b.with_logodds(lo)
    assert_found(a, b, truth, HoughMerger().propose(a, b))


def test_rejected_candidates_are_never_returned_again():
    a = plan_map(SQUARE)
    truth = Rigid2D(0.8, -0.5, math.radians(180.0))
    b = moved_map(SQUARE, truth)
    merger = HoughMerger()
    opts = MergeOptions()
    rejected: list[Rigid2D] = []
    cell = max(a.resolution, b.resolution)
    for _ in range(3):
        result = merger.propose(a, b, rejected, opts)
        if not result:
            assert "rejected" in result.reason or result.reason
            break
        for c in result.candidates:
            for r in rejected:
                assert not c.transform.close_to(r, dist=opts.reject_cells * cell,
                                                angle=math.radians(opts.reject_degrees))
        rejected.append(result.best.transform)
    assert len(rejected) >= 2
    # The truth, once rejected, is not proposed again.
    assert error(a, b, rejected[0], truth)[0] <= 1.0


def test_hset_limits_candidates_best_first():
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7))
    b = moved_map(OFFICE, Rigid2D(1, 1, 0.3), region=(3, 0, 10, 7))
    result = HoughMerger().propose(a, b, options=MergeOptions(hset=4))
    assert 1 <= len(result.candidates) <= 4
    scores = [c.score for c in result.candidates]
    assert scores == sorted(scores, reverse=True)
    assert all(c.merger == "hough" for c in result.candidates)


def test_time_budget_still_gives_a_result():
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7))
    b = moved_map(OFFICE, Rigid2D(1, 1, 0.3), region=(3, 0, 10, 7))
    result = HoughMerger().propose(a, b, options=MergeOptions(time_budget=1e-6))
    assert result and len(result.candidates) >= 1


# -- bad and degenerate input ------------------------------------------------

def test_all_unknown_map_is_no_match_with_reason():
    a = plan_map(OFFICE)
    empty = OccupancyGrid.empty((50, 50), 0.05)
    result = HoughMerger().propose(a, empty)
    assert not result and "no known cells" in result.reason


def test_map_without_occupied_cells_is_no_match_with_reason():
    a = plan_map(OFFICE)
    free = OccupancyGrid.from_states(np.full((60, 60), FREE, np.int8), 0.05)
    result = HoughMerger().propose(free, a)
    assert not result and "map a has no occupied cells" in result.reason


def test_tiny_maps_are_no_match():
    one = np.full((3, 3), FREE, np.int8)
    one[1, 1] = OCCUPIED
    g = OccupancyGrid.from_states(one, 0.05)
    result = HoughMerger().propose(g, g)
    assert not result and "too few occupied cells" in result.reason


def test_map_without_straight_lines_says_so():
    rng = np.random.default_rng(2)
    s = np.full((200, 200), FREE, np.int8)
    rr, cc = np.mgrid[0:200, 0:200]
    for _ in range(40):  # round blobs: no straight walls anywhere
        r0, c0, rad = rng.uniform(10, 190), rng.uniform(10, 190), rng.uniform(2, 8)
        s[(rr - r0) ** 2 + (cc - c0) ** 2 <= rad ** 2] = OCCUPIED
    blobs = OccupancyGrid.from_states(s, 0.05)
    result = HoughMerger().propose(plan_map(OFFICE), blobs)
    assert not result and "straight-line" in result.reason


def test_wrong_types_raise_map_format_error():
    a = plan_map(SQUARE)
    with pytest.raises(MapFormatError, match="OccupancyGrid"):
        HoughMerger().propose(a, np.zeros((10, 10), np.int8))  # type: ignore[arg-type]
    with pytest.raises(MapFormatError, match="dtype"):
        OccupancyGrid(np.array([["a", "b"], ["c", "d"]]), 0.05)


def test_projection_offsets_on_projections_shorter_than_the_highpass_window():
    # Regression: tiny maps (a few cells along an axis) made the high-pass filter
    # return a longer array than its input and crashed the merger node's iteration.
    from remmerg.local_merging.hough_spectra import _highpass, projection_offsets

    h = np.array([1.0, 2.0, 3.0, 4.0])
    assert _highpass(h, 11).shape == h.shape
    long = np.arange(40, dtype=float) % 7
    same = np.maximum(long - np.convolve(long, np.ones(11) / 11, mode="same"), 0.0)
    np.testing.assert_allclose(_highpass(long, 11), same)
    offs = projection_offsets(np.array([0.0, 0.1, 0.2, 0.3]), np.array([0.0, 0.1, 0.2]), 0.1, highpass=11)
    assert all(np.isfinite(offs))


def test_quarter_turns_try_every_rotation_a_quarter_turn_away_too():
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7))
    truth = Rigid2D(1.0, -0.5, math.radians(37.0))
    b = moved_map(OFFICE, truth, region=(3, 0, 10, 7))
    with_q = HoughMerger(HoughParams(quarter_turns=True)).propose(a, b)
    without = HoughMerger(HoughParams(quarter_turns=False)).propose(a, b)
    assert with_q.stats["rotations"] == 2 * without.stats["rotations"]
    assert_found(a, b, truth, with_q)
    assert_found(a, b, truth, without)


def test_coarser_lattice_option_still_finds_pairs_of_different_resolutions():
    merger = HoughMerger(HoughParams(coarser_lattice=True))
    a = plan_map(OFFICE, res=0.05, region=(0, 0, 7.5, 7))
    truth = Rigid2D(-2.0, 1.0, math.radians(61.0))
    b = moved_map(OFFICE, truth, res=0.1, region=(3, 0, 10, 7))
    assert_found(a, b, truth, merger.propose(a, b), cells=1.5)
    assert_found(b, a, truth.inverse(), merger.propose(b, a), cells=1.5)


def test_on_resolution_pools_a_finer_grid_occupied_first_then_free():
    from remmerg.local_merging.hough_grids import on_resolution

    s = np.full((6, 6), UNKNOWN, np.int8)
    s[0:3, 0:3] = FREE
    s[1, 1] = OCCUPIED          # one wall cell in the first coarse cell
    s[4, 4] = FREE              # one free cell in the last
    g = OccupancyGrid.from_states(s, 0.05, Rigid2D(1.0, 2.0, 0.3))
    pooled, lat = on_resolution(g, 0.15)
    assert lat.shape == (2, 2) and lat.resolution == pytest.approx(0.15)
    assert lat.origin.close_to(g.origin, dist=1e-12, angle=1e-12)
    assert pooled.tolist() == [[OCCUPIED, UNKNOWN], [UNKNOWN, FREE]]
    # Same resolution: the states as they are; coarser: resampled, shape scaled up.
    same, lat_same = on_resolution(g, 0.05)
    assert same is not None and lat_same.same_as(g.lattice)
    up, lat_up = on_resolution(g, 0.025)
    assert lat_up.shape == (12, 12) and up[2, 2] == OCCUPIED
