"""Global maps rendered from placed local maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from remmerg.errors import MapFormatError
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.maps.render import render_global, render_roots
from remmerg.maps.transform import Rigid2D


def grid(states: np.ndarray, res: float = 0.1, origin: Rigid2D | None = None) -> OccupancyGrid:
    return OccupancyGrid.from_states(states, res, origin)


def sample(rows: int = 8, cols: int = 12, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.choice(np.array([OCCUPIED, FREE, UNKNOWN], np.int8), size=(rows, cols), p=[.2, .5, .3])


def test_one_map_at_identity_is_itself():
    s = sample()
    g = grid(s, origin=Rigid2D(1.0, -2.0, 0.0))
    out = render_global({"m": g}, {"m": Rigid2D.identity()})
    assert out.origin.close_to(g.origin, dist=1e-9, angle=1e-9)
    assert np.array_equal(out.states(), s)


def test_a_quarter_turn_rotates_the_cells():
    s = sample()
    out = render_global({"m": grid(s)}, {"m": Rigid2D(0.0, 0.0, math.pi / 2)})
    assert out.shape == (12, 8)
    # +90 degrees takes +x (columns) to +y (rows): np.rot90 with row 0 at the bottom.
    assert np.array_equal(out.states(), np.flipud(np.rot90(np.flipud(s))))


def test_overlapping_maps_add_log_odds_and_conflicts_cancel():
    a = np.full((4, 4), FREE, np.int8)
    b = np.full((4, 4), FREE, np.int8)
    a[0, 0] = OCCUPIED                 # a says occupied, b (shifted) says free
    b[0, 2] = OCCUPIED                 # both say occupied
    ga, gb = grid(a), grid(b)
    poses = {"a": Rigid2D.identity(), "b": Rigid2D(-0.2, 0.0, 0.0)}  # b two cells left
    out = render_global({"a": ga, "b": gb}, poses)
    assert out.shape == (4, 6)
    lo = out.logodds
    # canvas col c = b col c, a col c - 2
    assert lo[0, 2] == pytest.approx(ga.logodds[0, 0] + gb.logodds[0, 2])  # occupied + occupied
    assert out.states()[0, 2] == OCCUPIED
    assert lo[1, 3] == pytest.approx(2 * ga.logodds[1, 1])                 # free + free
    assert out.states()[0, 0] == FREE and out.states()[0, 5] == FREE      # one map only
    conflict = render_global({"a": ga, "c": grid(np.where(a == OCCUPIED, FREE, OCCUPIED))},
                             {"a": Rigid2D.identity(), "c": Rigid2D.identity()})
    assert (conflict.states() == UNKNOWN).all()


def test_resolution_and_missing_maps():
    s = sample(20, 20)
    out = render_global({"m": grid(s)}, {"m": Rigid2D.identity()}, resolution=0.2)
    assert out.resolution == 0.2 and out.shape == (10, 10)
    with pytest.raises(MapFormatError):
        render_global({"m": grid(s)}, {})


def test_render_roots_uses_the_summary_poses():
    s1, s2 = sample(seed=1), sample(seed=2)
    maps = {"m1": grid(s1), "m2": grid(s2), "m3": grid(sample(seed=3))}
    summary = {"maps": {"m1": {"root": "h", "x": 0.0, "y": 0.0, "yaw": 0.0},
                        "m2": {"root": "h", "x": 2.0, "y": 0.0, "yaw": 0.0},
                        "m3": {"root": "m3", "x": 0.0, "y": 0.0, "yaw": 0.0},
                        "gone": {"root": "gone", "x": 0.0, "y": 0.0, "yaw": 0.0}}}
    out = render_roots(summary, maps)
    assert sorted(out) == ["h", "m3"]
    assert out["h"].shape == (8, 32)
    assert np.array_equal(out["h"].states()[:, :12], s1)
    assert np.array_equal(out["h"].states()[:, 20:], s2)
    assert (out["h"].states()[:, 12:20] == UNKNOWN).all()


def test_a_wild_pose_does_not_allocate_a_huge_canvas():
    g = grid(sample())
    with pytest.raises(MapFormatError, match="implausibly far"):
        render_global({"a": g, "b": g}, {"a": Rigid2D.identity(), "b": Rigid2D(1e6, 1e6, 0.0)})
