"""EvaLIM: distance grids, a hand-computed case, and its invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from remmerg.local_merging.evalim import (
    MIN_RULE_CELL,
    PairEvaluator,
    distance_grid,
    evalim,
    rule_cell,
)
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_array
from remmerg.maps.transform import Rigid2D

O, F, U = OCCUPIED, FREE, UNKNOWN  # noqa: E741 - short names keep the cell rows readable
NO_MIN = {"min_overlap": 0, "min_overlap_fraction": 0.0}

# Figure 3.8 of the thesis: a distance grid for target 'occupied' ('-' = unknown).
FIG_3_8 = """
- 0 0 1 2 1 1 2 3 4 4 3 2 - - -
- 0 0 0 1 0 0 1 2 3 3 2 1 0 - -
- - 0 - - 0 0 0 1 2 2 1 0 0 - -
- - - - - - - 0 1 2 2 - 0 - - -
"""


def _figure() -> tuple[np.ndarray, np.ndarray]:
    cells = [line.split() for line in FIG_3_8.strip().splitlines()]
    want = np.array([[-1 if c == "-" else int(c) for c in row] for row in cells], np.int32)
    # The map behind the figure: 0 = the target (occupied), '-' unknown, other
    # numbers are known non-target (free) cells.
    states = np.where(want == 0, O, np.where(want < 0, U, F)).astype(np.int8)
    return states, want


def test_distance_grid_reproduces_thesis_figure_3_8() -> None:
    states, want = _figure()
    np.testing.assert_array_equal(distance_grid(states, OCCUPIED), want)


# A = [O F F F F O F F F U]   B = [F F F O F F F F O F]   (one row, indices 0..9)
# Distance grids (L1; an unknown cell is a target with base value 1; unknown -> -1):
#   D_occ(B)  = [3 2 1 0 1 2 2 1 0 1]
#   D_free(B) = [0 0 0 1 0 0 0 0 1 0]
#   D_occ(A)  = [0 1 2 2 1 0 1 2 2 -1]   (index 8: min(3, 1 + 1) = 2, via the unknown)
#   D_free(A) = [1 0 0 0 0 1 0 0 0 -1]
#
# EvaLIM treats cells outside a map as unknown (a map padded with unknown cells
# scores the same as the map), so for the scores the rows are framed by a ring of
# free cells: 3 rows x 16 columns, the row in the middle at columns 3..12. The
# outside is then >= 2 cells from every cell of the row (1 + 2 > d_max for
# d_max <= 2), so the row's distance values above still hold; the ring adds
# 16 + 16 + 3 * 2 = 38 free cells known in both maps, all with D_free = 0.
# d_max = 2:
#   s_occ(A vs B): A occ at 0, 5 -> D_occ(B) 3 (dis), 2 (sim)          -> 1/2
#   s_occ(B vs A): B occ at 3, 8 (A known) -> D_occ(A) 2, 2: sim, sim  -> 2/2
#   s_free(A vs B): A free 1,2,3,4,6,7,8 + ring -> D_free(B) <= 1      -> 45/45
#   s_free(B vs A): B free where A known: 0,1,2,4,5,6,7 + ring -> D_free(A) <= 1 -> 45/45
#   s_occ = 0.75, s_free = 1, score = 0.5 * 0.75 + 0.5 * 1 = 0.875.
# d_max = 1: every D_occ checked above is >= 2 -> s_occ = 0; s_free = 1; score 0.5.
# d_max = 0: s_occ = 0; s_free(A vs B): D_free(B) = 1 at 3 and 8 -> 43/45;
#   s_free(B vs A): D_free(A) = 1 at 0 and 5 -> 43/45; score = 0.5 * 43/45.
# Overlap: 48 cells minus A's unknown one = 47.
ROW_A = [O, F, F, F, F, O, F, F, F, U]
ROW_B = [F, F, F, O, F, F, F, F, O, F]


def _row(values: list[int]) -> OccupancyGrid:
    s = np.full((3, 16), F, np.int8)
    s[1, 3:13] = values
    return OccupancyGrid.from_states(s, 0.1)


def test_hand_computed_distance_grids() -> None:
    a, b = np.array([ROW_A], np.int8), np.array([ROW_B], np.int8)
    assert distance_grid(b, OCCUPIED)[0].tolist() == [3, 2, 1, 0, 1, 2, 2, 1, 0, 1]
    assert distance_grid(b, FREE)[0].tolist() == [0, 0, 0, 1, 0, 0, 0, 0, 1, 0]
    assert distance_grid(a, OCCUPIED)[0].tolist() == [0, 1, 2, 2, 1, 0, 1, 2, 2, -1]
    assert distance_grid(a, FREE)[0].tolist() == [1, 0, 0, 0, 0, 1, 0, 0, 0, -1]


@pytest.mark.parametrize("d_max, s_occ, s_free", [(2, 0.75, 1.0), (1, 0.0, 1.0), (0, 0.0, 43 / 45)])
def test_hand_computed_scores(d_max: int, s_occ: float, s_free: float) -> None:
    r = evalim(_row(ROW_A), _row(ROW_B), Rigid2D.identity(), d_max=d_max, **NO_MIN)
    assert r.overlap_cells == 47 and r.reason == ""
    assert r.s_occ == pytest.approx(s_occ) and r.s_free == pytest.approx(s_free)
    assert r.score == pytest.approx(0.5 * s_occ + 0.5 * s_free)
    w = evalim(_row(ROW_A), _row(ROW_B), Rigid2D.identity(), d_max=d_max, w_occ=0.3, **NO_MIN)
    assert w.score == pytest.approx(0.3 * s_occ + 0.7 * s_free)


# -- a direct implementation from distance_grid, to check the dilation shortcut --------
def _direct(a_states: np.ndarray, b_states: np.ndarray, d_max: int) -> tuple[float, float, int]:
    """s_occ, s_free, overlap of two tri-state arrays on one lattice, by the definition."""
    known_a, known_b = a_states != U, b_states != U
    sims = {}
    for t in (O, F):
        da, db = distance_grid(a_states, t), distance_grid(b_states, t)
        ab = (a_states == t) & known_b
        ba = (b_states == t) & known_a
        s_ab = np.count_nonzero(ab & (db <= d_max)) / max(np.count_nonzero(ab), 1) if ab.any() else 0.0
        s_ba = np.count_nonzero(ba & (da <= d_max)) / max(np.count_nonzero(ba), 1) if ba.any() else 0.0
        sims[t] = 0.5 * (s_ab + s_ba)
    return sims[O], sims[F], int(np.count_nonzero(known_a & known_b))


def _random_states(seed: int, shape: tuple[int, int]) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.choice(np.array([O, F, U], np.int8), size=shape, p=[0.2, 0.5, 0.3])
    # Blobs of one state, like real maps, rather than pure noise.
    s = np.repeat(np.repeat(s, 2, axis=0), 2, axis=1)[: shape[0], : shape[1]]
    s[0, 0], s[-1, -1] = O, F
    return s


maps = st.builds(_random_states, st.integers(0, 2**32 - 1),
                 st.tuples(st.integers(3, 24), st.integers(3, 24)))
lattice_transforms = st.builds(
    lambda dx, dy, k: Rigid2D(0.1 * dx, 0.1 * dy, k * math.pi / 2),
    st.integers(-6, 6), st.integers(-6, 6), st.integers(0, 3))
def _off_half_cell(t: Rigid2D) -> bool:
    """Not an exact half-cell shift: there nearest-neighbour warping rounds a tie, and
    a window of the canvas may round it the other way than the whole canvas."""
    return all(abs(abs(math.remainder(v / 0.1, 1.0)) - 0.5) > 1e-6 for v in (t.x, t.y))


any_transforms = st.builds(Rigid2D, st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
                           st.floats(-math.pi, math.pi)).filter(_off_half_cell)


@settings(max_examples=60, deadline=None)
@given(a=maps, b=maps, t=st.one_of(lattice_transforms, any_transforms), d_max=st.integers(0, 4))
def test_dilation_matches_distance_grids(a, b, t, d_max) -> None:
    ga, gb = OccupancyGrid.from_states(a, 0.1), OccupancyGrid.from_states(b, 0.1)
    ev = PairEvaluator(ga, gb, d_max=d_max, **NO_MIN)
    r = ev.evaluate(t)
    win = ev._window(t)
    if win is None:
        assert r.score == 0.0 and r.overlap_cells == 0
        return
    # Reference: the whole padded canvas of A, B warped onto it by the same code.
    m = ev.margin
    a_pad = np.pad(a, m, constant_values=U)
    b_on = warp_array(b, gb.lattice, ev.canvas, t, fill=U)
    s_occ, s_free, overlap = _direct(a_pad, b_on, d_max)
    assert r.overlap_cells == overlap
    if abs(t.yaw % (math.pi / 2)) < 1e-12 or abs(t.yaw % (math.pi / 2) - math.pi / 2) < 1e-12:
        assert (r.s_occ, r.s_free) == pytest.approx((s_occ, s_free), abs=1e-12)
    else:
        # cv2's fixed-point nearest-neighbour could round a cell centre lying within
        # 1/1024 cell of a border differently on a window than on the whole canvas
        # (not seen in 900 random cases; the next test is exact by construction).
        assert (r.s_occ, r.s_free) == pytest.approx((s_occ, s_free), abs=0.05)


@settings(max_examples=40, deadline=None)
@given(a=maps, b=maps, t=st.one_of(lattice_transforms, any_transforms), d_max=st.integers(0, 4))
def test_dilation_matches_distance_grids_on_the_window(a, b, t, d_max) -> None:
    # The same, warping B exactly as the evaluator does (its window): exact for any T.
    ga, gb = OccupancyGrid.from_states(a, 0.1), OccupancyGrid.from_states(b, 0.1)
    ev = PairEvaluator(ga, gb, d_max=d_max, **NO_MIN)
    win = ev._window(t)
    assume(win is not None)
    r0, c0, r1, c1 = win
    lat = ev.canvas.sub(r0, c0, r1 - r0, c1 - c0)
    a_win = np.pad(a, ev.margin, constant_values=U)[r0:r1, c0:c1]
    b_win = warp_array(b, gb.lattice, lat, t, fill=U)
    s_occ, s_free, overlap = _direct(a_win, b_win, d_max)
    r = ev.evaluate(t)
    assert r.overlap_cells == overlap
    assert (r.s_occ, r.s_free) == pytest.approx((s_occ, s_free), abs=1e-12)


# -- properties --------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(a=maps, d_max=st.integers(0, 4), origin=any_transforms)
def test_self_under_identity_scores_one(a, d_max, origin) -> None:
    g = OccupancyGrid.from_states(a, 0.1)
    assert evalim(g, g, Rigid2D.identity(), d_max=d_max, **NO_MIN).score == 1.0
    # The same cells in another frame, placed back by the inverse of that frame.
    moved = OccupancyGrid.from_states(a, 0.1, origin)
    assert evalim(g, moved, origin.inverse(), d_max=d_max, **NO_MIN).score == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(a=maps, b=maps, t=st.one_of(lattice_transforms, any_transforms), d_max=st.integers(0, 3))
def test_symmetric_under_inverse(a, b, t, d_max) -> None:
    ga, gb = OccupancyGrid.from_states(a, 0.1), OccupancyGrid.from_states(b, 0.1)
    ab = evalim(ga, gb, t, d_max=d_max, **NO_MIN)
    ba = evalim(gb, ga, t.inverse(), d_max=d_max, **NO_MIN)
    lattice = abs(math.sin(2 * t.yaw)) < 1e-12 and all(
        abs(v / 0.1 - round(v / 0.1)) < 1e-9 for v in (t.x, t.y))
    if lattice:
        assert ab.score == pytest.approx(ba.score, abs=1e-12)
        assert ab.overlap_cells == ba.overlap_cells
    else:
        # Nearest-cell resampling of B onto A differs from A onto B when rotated.
        assume(min(ab.overlap_cells, ba.overlap_cells) >= 60)
        assert ab.score == pytest.approx(ba.score, abs=0.1)  # seen: <= 0.036


@settings(max_examples=40, deadline=None)
@given(a=maps, b=maps, t=lattice_transforms)
def test_non_decreasing_in_d_max(a, b, t) -> None:
    ga, gb = OccupancyGrid.from_states(a, 0.1), OccupancyGrid.from_states(b, 0.1)
    scores = [evalim(ga, gb, t, d_max=d, **NO_MIN).score for d in range(6)]
    assert all(x <= y for x, y in zip(scores, scores[1:], strict=False)), scores


def _room(rows: int, cols: int, right_wall: int) -> np.ndarray:
    s = np.full((rows + 4, cols + 6), U, np.int8)
    s[1:rows + 1, 1:right_wall] = F
    s[0, 0:right_wall + 1] = s[rows + 1, 0:right_wall + 1] = O
    s[0:rows + 2, 0] = s[0:rows + 2, right_wall] = O
    return s


@settings(max_examples=30, deadline=None)
@given(rows=st.integers(10, 40), cols=st.integers(10, 40))
def test_wall_shifted_by_one_cell(rows, cols) -> None:
    a = OccupancyGrid.from_states(_room(rows, cols, cols), 0.05)
    b = OccupancyGrid.from_states(_room(rows, cols, cols + 1), 0.05)  # right wall one further
    at2 = evalim(a, b, Rigid2D.identity(), d_max=2)
    at0 = evalim(a, b, Rigid2D.identity(), d_max=0)
    assert at2.score >= 0.9
    assert at0.score < at2.score


def test_minimum_overlap_forces_zero() -> None:
    s = _random_states(3, (40, 40))
    g = OccupancyGrid.from_states(s, 0.1)
    corner = Rigid2D(3.7, 3.7, 0.0)  # only a 3 x 3 cell corner overlaps
    r = evalim(g, g, corner)
    assert r.score == 0.0 and r.overlap_cells > 0 and "minimum" in r.reason
    assert evalim(g, g, corner, **NO_MIN).score > 0.0
    far = evalim(g, g, Rigid2D(100.0, 0.0, 0.0))
    assert far.score == 0.0 and far.reason == "no overlap"
    empty = OccupancyGrid.empty((5, 5), 0.1)
    assert evalim(g, empty, Rigid2D.identity()).reason == "a map has no known cells"


def test_different_resolutions_use_the_finer_lattice() -> None:
    coarse = _random_states(5, (15, 12))
    fine_b = np.repeat(np.repeat(_random_states(6, (15, 12)), 2, axis=0), 2, axis=1)
    a = OccupancyGrid.from_states(coarse, 0.1)
    a_fine = OccupancyGrid.from_states(np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1), 0.05)
    b = OccupancyGrid.from_states(fine_b, 0.05)
    t = Rigid2D(0.2, -0.1, 0.0)
    # d_max counts the coarser map's cells: 2 cells of 0.1 m are 4 of the 0.05 lattice.
    assert evalim(a, b, t, d_max=2, **NO_MIN) == evalim(a_fine, b, t, d_max=4, **NO_MIN)
    assert evalim(a, b, t, d_max=0, **NO_MIN) == evalim(a_fine, b, t, d_max=0, **NO_MIN)


def test_the_distance_tolerance_counts_cells_of_the_coarser_map() -> None:
    """d_max is in cells of the coarser map (issue 13: fleets that mix resolutions):
    walls 0.15 m off are within 2 cells of a 0.1 m map, not of a 0.05 m one."""
    fine = np.full((80, 80), F, np.int8)
    fine[[10, 11, 60, 61], :] = O
    fine[:, [20, 21]] = O
    shifted = np.roll(fine, 3, axis=0)  # 0.15 m
    g_fine = OccupancyGrid.from_states(fine, 0.05)
    g_shift = OccupancyGrid.from_states(shifted, 0.05)
    g_coarse = OccupancyGrid.from_states(shifted[::2, ::2], 0.1)
    assert evalim(g_fine, g_coarse, Rigid2D.identity(), **NO_MIN).score >= 0.99
    assert evalim(g_fine, g_shift, Rigid2D.identity(), **NO_MIN).score < 0.9


def test_the_distance_tolerance_never_counts_cells_finer_than_5_cm() -> None:
    """The same walls, 0.09 m off, mapped at 0.05 m and at 0.03 m: both within the
    tolerance of d_max 2 (0.1 m), whatever grid the robots chose (issue 13)."""
    def walls(res: float, shift_m: float) -> OccupancyGrid:
        n = int(round(4.0 / res))
        s = np.full((n, n), F, np.int8)
        for y in (0.5, 3.0):
            s[int(round((y + shift_m) / res)), :] = O
        s[:, int(round(1.0 / res))] = O
        return OccupancyGrid.from_states(s, res)

    for res in (0.05, 0.03):
        assert evalim(walls(res, 0.0), walls(res, 0.09), Rigid2D.identity(), **NO_MIN).score >= 0.99
    assert PairEvaluator(walls(0.03, 0.0), walls(0.03, 0.0)).d_max == 3  # 2 x 0.05 m / 0.03 m
    assert PairEvaluator(walls(0.05, 0.0), walls(0.05, 0.0)).d_max == 2
    assert rule_cell(0.03) == MIN_RULE_CELL and rule_cell(0.03, 0.1) == 0.1
    # d_max 0 is still direct cell comparison at any resolution.
    assert PairEvaluator(walls(0.03, 0.0), walls(0.03, 0.0), d_max=0).d_max == 0


def test_the_dmax_help_names_the_smallest_cell() -> None:
    from remmerg.tools.common import D_MAX_HELP

    assert f"{MIN_RULE_CELL:g} m" in D_MAX_HELP
    from remmerg.tools.judging import MIN_CELL

    assert MIN_CELL == MIN_RULE_CELL  # the benchmarks judge errors in the rule's unit


def test_cached_evaluator_equals_one_shot() -> None:
    a = OccupancyGrid.from_states(_random_states(7, (30, 30)), 0.1)
    b = OccupancyGrid.from_states(_random_states(8, (25, 35)), 0.1)
    ev = PairEvaluator(a, b, **NO_MIN)
    for t in (Rigid2D(0.3, 0.2, 0.4), Rigid2D(-0.5, 0.1, -2.0), Rigid2D.identity()):
        assert ev.evaluate(t) == evalim(a, b, t, **NO_MIN)


def test_bad_arguments() -> None:
    g = _row(ROW_A)
    with pytest.raises(ValueError, match="d_max"):
        evalim(g, g, Rigid2D.identity(), d_max=-1)
    with pytest.raises(ValueError, match="w_occ"):
        evalim(g, g, Rigid2D.identity(), w_occ=1.5)
    with pytest.raises(ValueError, match="target"):
        distance_grid(np.zeros((2, 2), np.int8), UNKNOWN)
    assert Lattice((3, 16), 0.1).same_as(g.lattice)


def test_frozen_pairs_share_one_evaluator() -> None:
    from remmerg.local_merging.local_merger import MergeOptions

    s = np.full((30, 30), FREE, np.int8)
    s[10, 5:25] = OCCUPIED
    a, b = OccupancyGrid.from_states(s, 0.1), OccupancyGrid.from_states(s, 0.1)
    opts = MergeOptions()
    assert opts.evaluator(a, b) is not opts.evaluator(a, b)  # writable grids: one each
    a.freeze(), b.freeze()
    ev = opts.evaluator(a, b)
    assert opts.evaluator(a, b) is ev and MergeOptions(hset=3).evaluator(a, b) is ev
    assert MergeOptions(d_max=1).evaluator(a, b) is not ev  # other EvaLIM options
    assert opts.evaluator(b, a) is not ev
    fresh = PairEvaluator(a, b)
    t = Rigid2D(0.02, -0.01, 0.01)
    assert ev.evaluate(t) == fresh.evaluate(t)
