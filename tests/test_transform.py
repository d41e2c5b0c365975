"""Rigid2D algebra and warping grids between frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_array, warp_grid
from remmerg.maps.transform import Rigid2D, wrap_angle

coords = st.floats(-1e3, 1e3)
angles = st.floats(-10.0, 10.0)
transforms = st.builds(Rigid2D, coords, coords, angles)
points = st.lists(st.tuples(coords, coords), min_size=1, max_size=5).map(np.array)


@given(t=transforms)
def test_compose_with_inverse_is_identity(t: Rigid2D) -> None:
    for i in (t @ t.inverse(), t.inverse() @ t):
        assert i.close_to(Rigid2D.identity(), dist=1e-9, angle=1e-12)


@given(a=transforms, b=transforms, p=points)
def test_compose_applies_right_first(a: Rigid2D, b: Rigid2D, p: np.ndarray) -> None:
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-8)
    np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), atol=1e-9)


@given(t=transforms)
def test_matrix_round_trip_and_wrapping(t: Rigid2D) -> None:
    assert -math.pi <= t.yaw < math.pi
    assert Rigid2D.from_matrix(t.matrix()).close_to(t, dist=1e-9, angle=1e-12)


def test_convention_p_a_equals_r_p_b_plus_t() -> None:
    # Yaw +90 deg turns B's x axis into A's y axis, then the translation applies.
    t = Rigid2D(1.0, 2.0, math.pi / 2)
    np.testing.assert_allclose(t.apply([1.0, 0.0]), [1.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(t.inverse().apply([1.0, 3.0]), [1.0, 0.0], atol=1e-12)
    assert wrap_angle(math.pi) == -math.pi and wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_invalid_and_quantised() -> None:
    with pytest.raises(ValueError, match="finite"):
        Rigid2D(float("nan"), 0.0, 0.0)
    a, b = Rigid2D(1.001, 2.0, 0.3), Rigid2D(1.002, 2.001, 0.3001)
    assert a.quantised(cell=0.05) == b.quantised(cell=0.05)
    assert a.quantised(cell=0.05) != Rigid2D(1.2, 2.0, 0.3).quantised(cell=0.05)
    # yaw keys wrap: just below +pi and -pi share a key.
    assert Rigid2D(0, 0, math.pi - 1e-6).quantised(cell=1.0) == Rigid2D(0, 0, -math.pi).quantised(cell=1.0)
    assert Rigid2D(1.0, -2.0, 0.5).as_dict() == {"x": 1.0, "y": -2.0, "yaw": 0.5}


# -- warping ---------------------------------------------------------------------------
def _blobs(seed: int, shape: tuple[int, int]) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.choice(np.array([OCCUPIED, FREE, UNKNOWN], np.int8), size=(shape[0] // 3 + 1, shape[1] // 3 + 1))
    return np.repeat(np.repeat(s, 3, axis=0), 3, axis=1)[: shape[0], : shape[1]]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), shape=st.tuples(st.integers(4, 30), st.integers(4, 30)),
       t=st.builds(Rigid2D, st.floats(-2, 2), st.floats(-2, 2), st.floats(-math.pi, math.pi)))
def test_warp_there_and_back_restores_within_one_cell(seed, shape, t) -> None:
    s = _blobs(seed, shape)
    g = OccupancyGrid.from_states(s, 0.1)
    # A lattice in the target frame that holds the whole moved map.
    corners = t.apply(g.lattice.corners_world())
    lo = np.floor(corners.min(axis=0) / 0.1) - 2
    hi = np.ceil(corners.max(axis=0) / 0.1) + 2
    big = Lattice((int(hi[1] - lo[1]), int(hi[0] - lo[0])), 0.1, Rigid2D(lo[0] * 0.1, lo[1] * 0.1, 0.0))
    back = warp_grid(warp_grid(g, t, big), t.inverse(), g.lattice).states()
    # Every cell comes back with its own state or that of a neighbour (8-connected):
    # two nearest-cell resamplings move a cell centre by at most ~0.7 cell each.
    padded = np.pad(s, 1, constant_values=UNKNOWN)
    near = np.zeros(s.shape, bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= padded[1 + dr:1 + dr + s.shape[0], 1 + dc:1 + dc + s.shape[1]] == back
    assert near.all()
    assert np.count_nonzero(back == s) >= 0.6 * s.size


@given(t=st.builds(Rigid2D, st.integers(-5, 5).map(lambda v: 0.1 * v), st.integers(-5, 5).map(lambda v: 0.1 * v),
                   st.integers(0, 3).map(lambda k: k * math.pi / 2)))
def test_lattice_aligned_warp_is_exact(t: Rigid2D) -> None:
    s = _blobs(1, (12, 9))
    g = OccupancyGrid.from_states(s, 0.1)
    big = Lattice((40, 40), 0.1, Rigid2D(-2.0, -2.0, 0.0))
    back = warp_grid(warp_grid(g, t, big), t.inverse(), g.lattice)
    assert (back.states() == s).all()


def test_warp_onto_finer_and_coarser_lattices() -> None:
    s = _blobs(2, (6, 8))
    g = OccupancyGrid.from_states(s, 0.1, Rigid2D(0.3, -0.2, 0.0))
    fine = Lattice((12, 16), 0.05, g.origin)
    up = warp_grid(g, Rigid2D.identity(), fine).states()
    assert (up == np.repeat(np.repeat(s, 2, axis=0), 2, axis=1)).all()
    down = warp_grid(OccupancyGrid(warp_grid(g, Rigid2D.identity(), fine).logodds, 0.05, g.origin),
                     Rigid2D.identity(), g.lattice).states()
    assert (down == s).all()


def test_warp_array_dtypes_and_fill() -> None:
    src = Lattice((3, 3), 1.0)
    dst = Lattice((3, 6), 1.0, Rigid2D(-2.0, 0.0, 0.0))  # column 0 covers x in [-2, -1]
    t = Rigid2D(0.0, 0.0, 0.3)  # not lattice-aligned: goes through cv2
    for dtype in (np.uint8, np.int8, np.int16, np.uint16, np.float32, np.float64, np.bool_):
        a = np.ones((3, 3), dtype)
        out = warp_array(a, src, dst, t, fill=0)
        assert out.dtype == a.dtype and out.shape == (3, 6)
        # dst cell (1, 2) centre (0.5, 1.5) turns back to (0.92, 1.29): src cell (1, 0).
        assert out[:, 0].sum() == 0 and out[1, 2] == 1
    i8 = np.full((3, 3), -1, np.int8)
    assert (warp_array(i8, src, dst, Rigid2D.identity(), fill=-1) == -1).all()
