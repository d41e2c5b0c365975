"""OccupancyGrid and Lattice: states, thresholds, cell <-> world."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from remmerg.errors import MapFormatError
from remmerg.maps.grid import (
    FREE,
    LOGODDS_FREE,
    LOGODDS_OCCUPIED,
    OCCUPIED,
    UNKNOWN,
    Lattice,
    OccupancyGrid,
    logit,
)
from remmerg.maps.transform import Rigid2D

lattices = st.builds(
    Lattice,
    st.tuples(st.integers(1, 50), st.integers(1, 50)),
    st.floats(0.01, 1.0),
    st.builds(Rigid2D, st.floats(-100, 100), st.floats(-100, 100), st.floats(-math.pi, math.pi)),
)


@given(lat=lattices, data=st.data())
def test_cell_world_round_trip(lat: Lattice, data) -> None:
    r = data.draw(st.integers(0, lat.rows - 1))
    c = data.draw(st.integers(0, lat.cols - 1))
    xy = lat.cell_to_world(r, c)
    assert lat.world_to_cell(xy[None, :]).tolist() == [[r, c]]
    assert lat.contains(np.array([[r, c]]))[0]


def test_cell_centres_and_corners() -> None:
    # Cell (r, c) covers [c, c+1) x [r, r+1) in cell units from the origin corner.
    lat = Lattice((2, 3), 0.5, Rigid2D(10.0, 20.0, 0.0))
    np.testing.assert_allclose(lat.cell_to_world(1, 2), [10.0 + 1.25, 20.0 + 0.75])
    np.testing.assert_allclose(lat.corners_world(), [[10, 20], [11.5, 20], [11.5, 21], [10, 21]])
    assert lat.world_to_cell([[10.0, 20.0], [9.99, 20.0], [11.49, 20.99]]).tolist() == [[0, 0], [0, -1], [1, 2]]
    assert not lat.contains(np.array([[0, -1]]))[0]
    sub = lat.sub(1, 1, 5, 5)
    np.testing.assert_allclose(sub.cell_to_world(0, 0), lat.cell_to_world(1, 1))


def test_rotated_lattice() -> None:
    lat = Lattice((2, 2), 1.0, Rigid2D(0.0, 0.0, math.pi / 2))
    # Column direction is the world +y axis, row direction the world -x axis.
    np.testing.assert_allclose(lat.cell_to_world(0, 1), [-0.5, 1.5], atol=1e-12)
    assert lat.same_as(Lattice((2, 2), 1.0, Rigid2D(0.0, 0.0, math.pi / 2 + 1e-12)))
    assert not lat.same_as(Lattice((2, 2), 1.0))


def test_states_and_thresholds() -> None:
    s = np.array([[OCCUPIED, FREE, UNKNOWN]], np.int8)
    g = OccupancyGrid.from_states(s, 0.05)
    assert (g.states() == s).all() and g.states().dtype == np.int8
    assert g.logodds.dtype == np.float32
    np.testing.assert_allclose(g.logodds[0], [LOGODDS_OCCUPIED, LOGODDS_FREE, 0.0], rtol=1e-6)
    np.testing.assert_allclose(g.probabilities()[0], [0.9, 0.1, 0.5], rtol=1e-6)
    assert g.known_count() == 2
    # ROS semantics: strictly above occupied_thresh, strictly below free_thresh.
    lo = np.array([[logit(0.66), logit(0.64), logit(0.19), logit(0.2)]], np.float32)
    assert OccupancyGrid(lo, 1.0).states().tolist() == [[OCCUPIED, UNKNOWN, FREE, UNKNOWN]]
    strict = OccupancyGrid(lo, 1.0, occupied_thresh=0.7, free_thresh=0.1)
    assert strict.states().tolist() == [[UNKNOWN] * 4]


def test_known_bbox_copy_and_empty() -> None:
    s = np.full((6, 7), UNKNOWN, np.int8)
    s[2:4, 1:6] = FREE
    s[4, 3] = OCCUPIED
    g = OccupancyGrid.from_states(s, 0.1)
    assert g.known_bbox() == (2, 1, 3, 5)
    c = g.copy()
    c.logodds[:] = 0
    assert g.known_count() == 11 and c.known_bbox() is None
    e = OccupancyGrid.empty((3, 4), 0.2)
    assert e.shape == (3, 4) and e.known_count() == 0
    w = g.with_logodds(np.zeros((2, 2)))
    assert w.shape == (2, 2) and w.resolution == 0.1


@pytest.mark.parametrize("make, problem", [
    (lambda: OccupancyGrid(np.zeros(5), 0.1), "2-D"),
    (lambda: OccupancyGrid(np.array([[np.nan]]), 0.1), "finite"),
    (lambda: OccupancyGrid(np.zeros((2, 2)), 0.0), "resolution"),
    (lambda: OccupancyGrid(np.zeros((2, 2)), float("inf")), "resolution"),
    (lambda: OccupancyGrid(np.zeros((2, 2)), 0.1, free_thresh=0.7), "thresholds"),
    (lambda: OccupancyGrid(np.array([["a"]]), 0.1), "real numbers"),
    (lambda: OccupancyGrid.from_states(np.array([[5]]), 0.1), "tri-state"),
    (lambda: Lattice((-1, 2), 0.1), "negative"),
])
def test_invalid_grids(make, problem: str) -> None:
    with pytest.raises(MapFormatError, match=problem):
        make()


def test_frozen_grid_computes_its_states_once() -> None:
    s = np.full((5, 6), UNKNOWN, np.int8)
    s[1:4, 1:5] = FREE
    s[2, 2] = OCCUPIED
    g = OccupancyGrid.from_states(s, 0.1)
    assert not g.frozen and g.states() is not g.states()  # recomputed while writable
    assert g.freeze() is g and g.frozen
    first = g.states()
    assert first is g.states() and np.array_equal(first, s)
    with pytest.raises(ValueError):
        first[0, 0] = OCCUPIED  # shared: read-only
    with pytest.raises(ValueError):
        g.logodds[0, 0] = 5.0
    g.occupied_thresh = 0.95  # a changed threshold is not served from the cache
    assert g.states() is not first


def test_pickled_frozen_grid_drops_the_cache() -> None:
    import pickle

    g = OccupancyGrid.from_states(np.array([[OCCUPIED, FREE], [UNKNOWN, FREE]], np.int8), 0.1).freeze()
    g.states()
    back = pickle.loads(pickle.dumps(g))
    assert back._states is None and np.array_equal(back.states(), g.states())
    assert back.logodds.flags.writeable  # a copy, writable again
