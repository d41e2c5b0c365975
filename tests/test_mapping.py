"""The modified binary Bayes filter (thesis 4.3) and the Mapper's geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.robot_side.mapping import (
    FilterParams,
    Mapper,
    apply_free,
    apply_occupied,
    disc_offsets,
)
from remmerg.robot_side.world import World


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def state_of(lo: float, p: FilterParams) -> int:
    g = OccupancyGrid(np.array([[lo]], np.float32), 0.1, occupied_thresh=p.occupied_thresh,
                      free_thresh=p.free_thresh)
    return int(g.states()[0, 0])


def test_log_odds_decrease_is_thesis_value():
    p = FilterParams()
    assert p.change_time == 2.5 and p.rate == 50.0
    assert p.decrease == pytest.approx(0.008)
    assert p.free_step == pytest.approx(-0.008)


@pytest.mark.parametrize("rate", [10.0, 50.0, 100.0])
def test_saturated_occupied_cell_turns_free_in_change_time(rate):
    p = FilterParams(rate=rate)
    n = round(p.change_time * rate)  # observations in t = 2.5 s
    lo = np.full((1, 1), p.l_max, np.float32)  # the strongest 'occupied' belief
    idx = np.array([0], np.intp)
    assert state_of(float(lo[0, 0]), p) == OCCUPIED
    for _ in range(n - 1):
        apply_free(lo, idx, p)
        assert state_of(float(lo[0, 0]), p) != FREE
    apply_free(lo, idx, p)
    assert state_of(float(lo[0, 0]), p) == FREE
    assert float(lo[0, 0]) == pytest.approx(p.l_max - 1.0, abs=1e-5)


def test_occupied_follows_bayes_update_exactly():
    p = FilterParams(p_hit=0.6, prior=0.5)
    lo = np.full((1, 1), -p.l_max, np.float32)
    idx = np.array([0], np.intp)
    expected = -p.l_max
    for _ in range(6):
        apply_occupied(lo, idx, p)
        expected = min(expected + logit(0.6) - logit(0.5), p.l_max)  # eq. 4.1, clamped
        assert float(lo[0, 0]) == pytest.approx(expected, abs=1e-6)
    assert float(lo[0, 0]) == pytest.approx(p.l_max)


def test_bayes_update_uses_the_prior():
    p = FilterParams(p_hit=0.7, prior=0.4, l_max=0.9)
    assert p.hit_step == pytest.approx(logit(0.7) - logit(0.4))
    b = FilterParams(free_rule="bayes", p_free=0.35)
    assert b.free_step == pytest.approx(logit(0.35))


def test_one_hit_makes_unknown_occupied_and_free_clamps():
    p = FilterParams()
    lo = np.zeros((1, 3), np.float32)
    apply_occupied(lo, np.array([0], np.intp), p)
    assert state_of(float(lo[0, 0]), p) == OCCUPIED
    assert state_of(float(lo[0, 1]), p) == UNKNOWN  # never observed
    for _ in range(1000):
        apply_free(lo, np.array([2], np.intp), p)
    assert float(lo[0, 2]) == pytest.approx(-p.l_max)


def test_plain_bayes_free_rule_erases_walls_much_faster():
    """The reason for the modification: 'free' updates of plain Bayes swamp the hits."""
    mod, plain = FilterParams(), FilterParams(free_rule="bayes")
    counts = []
    for p in (mod, plain):
        lo = np.full((1, 1), p.l_max, np.float32)
        n = 0
        while state_of(float(lo[0, 0]), p) != FREE:
            apply_free(lo, np.array([0], np.intp), p)
            n += 1
        counts.append(n)
    assert counts[0] == 125 and counts[1] <= 3


@pytest.mark.parametrize("kw, match", [
    ({"rate": 0}, "positive"), ({"p_hit": 1.0}, "p_hit"), ({"l_max": 1.2}, "l_max"),
    ({"free_rule": "fast"}, "free_rule"),
])
def test_bad_params_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        FilterParams(**kw)


def test_footprint_marks_the_robot_disc_free():
    m = Mapper(0.05, footprint_radius=0.17)
    for _ in range(60):  # 1.2 s at 50 Hz
        m.update_footprint(0.4, -0.3)
    g = m.grid()
    free = g.states() == FREE
    n_disc = len(disc_offsets(0.17, 0.05))
    assert free.sum() == n_disc
    assert abs(n_disc - math.pi * 0.17**2 / 0.05**2) < 0.15 * n_disc
    centre = g.lattice.world_to_cell(np.array([0.4, -0.3]))
    assert free[centre[0], centre[1]]
    far = g.lattice.world_to_cell(np.array([0.4 + 0.25, -0.3]))  # beyond the disc
    assert not (g.lattice.contains(far) and free[far[0], far[1]])


def test_bump_marks_the_contact_point_on_the_bumper_arc():
    m = Mapper(0.1, footprint_radius=0.17)
    m.update_bumps(1.0, 2.0, math.pi / 2, [0.0])  # heading +y, contact straight ahead
    g = m.grid()
    occ = np.argwhere(g.states() == OCCUPIED)
    assert len(occ) == 1
    centre = g.lattice.cell_to_world(*occ[0])
    assert centre[0] == pytest.approx(1.05) and centre[1] == pytest.approx(2.25)


def test_map_grows_and_keeps_the_frame():
    m = Mapper(0.1, chunk=2.0)
    pts = [(0.0, 0.0), (30.0, -12.0), (-25.0, 40.0)]
    for x, y in pts:
        for _ in range(130):
            m.update_footprint(x, y)
    g = m.grid()
    assert g.origin.yaw == 0.0
    s = g.states()
    for x, y in pts:
        r, c = g.lattice.world_to_cell(np.array([x, y]))
        assert s[r, c] == FREE
    assert s.shape[0] >= 520 and s.shape[1] >= 550


def _square_room(size: float = 4.0, res: float = 0.05) -> OccupancyGrid:
    n = round(size / res)
    s = np.full((n, n), FREE, np.int8)
    s[:2], s[-2:], s[:, :2], s[:, -2:] = OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED
    return OccupancyGrid.from_states(s, res)


def test_range_scan_marks_walls_occupied_and_interior_free():
    room = _square_room()
    world = World.from_grid(room)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    ranges = world.raycast(2.0, 2.0, angles, 3.5)
    assert np.isfinite(ranges).all()
    m = Mapper(0.05)
    for _ in range(20):
        m.update_scan(2.0, 2.0, angles, ranges, 3.5, rate=10.0)
    g = m.grid()
    s = g.states()
    # Every occupied cell lies on the room's wall (within a cell), interior mostly free.
    occ = g.lattice.cell_to_world(*np.nonzero(s == OCCUPIED))
    d_wall = np.minimum.reduce([occ[:, 0], occ[:, 1], 4.0 - occ[:, 0], 4.0 - occ[:, 1]])
    assert len(occ) > 200 and (d_wall < 0.2).all()
    inner = g.lattice.world_to_cell(np.array([[1.0, 1.0], [3.0, 3.0], [2.0, 3.5], [0.4, 2.0]]))
    assert (s[inner[:, 0], inner[:, 1]] == FREE).all()
    outside = g.lattice.world_to_cell(np.array([-0.3, 2.0]))
    assert not g.lattice.contains(outside) or s[outside[0], outside[1]] == UNKNOWN


def test_no_return_rays_free_up_to_max_range_only():
    m = Mapper(0.1)
    angles = np.linspace(-math.pi, math.pi, 180, endpoint=False)
    for _ in range(10):
        m.update_scan(0.0, 0.0, angles, np.full(180, np.inf), 1.0, rate=5.0)
    g = m.grid()
    pts = g.lattice.cell_to_world(*np.nonzero(g.states() == FREE))
    assert (np.hypot(pts[:, 0], pts[:, 1]) <= 1.0 + 0.08).all()
    assert (g.states() != OCCUPIED).all() and len(pts) > 250


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from("fo"), max_size=300),
       st.sampled_from(["decrease", "bayes"]), st.floats(1.0, 200.0))
def test_filter_matches_a_scalar_reference_and_stays_clamped(ops, rule, rate):
    p = FilterParams(rate=rate, free_rule=rule)
    lo = np.zeros((1, 1), np.float32)
    ref = 0.0
    idx = np.array([0], np.intp)
    for op in ops:
        if op == "o":
            apply_occupied(lo, idx, p)
            ref = min(ref + p.hit_step, p.l_max)
        else:
            apply_free(lo, idx, p)
            ref = max(ref + p.free_step, -p.l_max)
        assert -p.l_max - 1e-6 <= float(lo[0, 0]) <= p.l_max + 1e-6
    assert float(lo[0, 0]) == pytest.approx(ref, abs=1e-4)


def test_hits_that_grow_the_map_land_in_the_grown_map():
    """Regression: a hit outside the array used to index the array from before the growth."""
    m = Mapper(0.1, chunk=1.0)
    m.update_footprint(0.0, 0.0)
    m.update_hits(np.array([[30.03, 40.04], [-12.03, 5.04]]))  # off cell boundaries
    m.update_bumps(-20.0, -3.04, 0.0, [0.0])
    g = m.grid()
    s = g.states()
    for x, y in [(30.03, 40.04), (-12.03, 5.04), (-20.0 + 0.17 + 0.05, -3.04)]:
        r, c = g.lattice.world_to_cell(np.array([x, y]))
        assert s[r, c] == OCCUPIED
    assert (s == OCCUPIED).sum() == 3


def test_close_range_hits_beyond_the_bumper():
    m = Mapper(0.05, footprint_radius=0.17)
    m.update_bumps(0.0, 0.0, 0.0, [0.0, math.pi / 2], beyond=[0.1, 0.0])
    g = m.grid()
    occ = g.lattice.cell_to_world(*np.nonzero(g.states() == OCCUPIED))
    assert sorted(np.round(np.hypot(occ[:, 0], occ[:, 1]), 2)) == pytest.approx([0.2, 0.3], abs=0.04)


def test_footprint_at_50_hz_clears_a_saturated_wall_cell_in_2_5_s():
    m = Mapper(0.1, FilterParams(rate=50.0), footprint_radius=0.17)
    for _ in range(5):  # saturate the cell at the robot's centre
        m.update_hits(np.array([[0.05, 0.05]]))
    cell = m.grid().lattice.world_to_cell(np.array([0.05, 0.05]))
    assert m.grid().states()[cell[0], cell[1]] == OCCUPIED
    for k in range(1, 126):  # the robot now stands on it: one 'free' observation per 20 ms
        m.update_footprint(0.05, 0.05)
        g = m.grid()
        r, c = g.lattice.world_to_cell(np.array([0.05, 0.05]))
        assert (g.states()[r, c] == FREE) == (k >= 125), k  # free after 125 x 20 ms = 2.5 s
