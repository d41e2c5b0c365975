"""Correlation local merger: synthetic rooms rotated and shifted by known amounts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_features import RES, assert_close, make_pair, room

from remmerg.local_merging.correlation import CorrelationMerger, sharpen, wall_field
from remmerg.local_merging.local_merger import MergeOptions, get_merger
from remmerg.local_merging.views import map_view
from remmerg.maps.grid import FREE, OccupancyGrid
from remmerg.maps.transform import Rigid2D


@pytest.mark.parametrize("kind,yaw,shift", [
    ("curved", -58.0, (0.6, 0.5)),
    ("diagonal", 144.0, (-0.7, 0.2)),
    ("clutter", 12.5, (0.4, -0.9)),
])
def test_correlation_recovers_known_transform(kind: str, yaw: float,
                                              shift: tuple[float, float]) -> None:
    a, b, truth = make_pair(room(kind, seed=1), yaw, shift)
    result = get_merger("correlation").propose(a, b, (), MergeOptions())
    assert result and result.merger == "correlation"
    assert result.best is not None and result.best.merger == "correlation"
    assert result.best.score >= 0.95
    assert_close(result.best.transform, truth, b)


def test_correlation_handles_different_resolutions() -> None:
    a, b, truth = make_pair(room("curved"), -100.0, (0.2, 0.3), res_b=2 * RES)
    result = CorrelationMerger().propose(a, b)
    assert result.best is not None
    assert_close(result.best.transform, truth, b, cell=2 * RES)


def test_wall_free_map_gives_falsy_result_with_reason() -> None:
    flat = OccupancyGrid.from_states(np.full((120, 120), FREE, np.int8), RES)
    a, _, _ = make_pair(room("clutter"), 10.0, (0.0, 0.0))
    result = CorrelationMerger().propose(a, flat)
    assert not result and "occupied" in result.reason and result.merger == "correlation"


def test_correlation_is_deterministic() -> None:
    a, b, _ = make_pair(room("diagonal"), 70.0, (0.1, 0.1))
    r1 = CorrelationMerger().propose(a, b, (), MergeOptions(seed=1))
    r2 = CorrelationMerger().propose(a, b, (), MergeOptions(seed=1))
    assert [c.as_dict() for c in r1.candidates] == [c.as_dict() for c in r2.candidates]


def test_wall_field_is_centred_on_known_cells_and_zero_on_unknown() -> None:
    occ = np.zeros((20, 20), bool)
    occ[10, :] = True
    known = np.zeros((20, 20), bool)
    known[5:15] = True
    f = wall_field(occ, known, 1.5)
    assert abs(float(f[known].mean())) < 1e-5
    assert np.all(f[~known] == 0)
    assert f[10, 3] == f.max() and f[5, 3] < 0


def test_sharpen_in_a_window_fixes_an_offset_pose_like_the_whole_maps() -> None:
    a, b, truth = make_pair(room("clutter", seed=2), 25.0, (0.3, -0.2))
    va, vb = map_view(a, RES), map_view(b, RES)
    assert va is not None and vb is not None
    start = Rigid2D(1.5 * RES, -RES, math.radians(0.6)) @ truth
    whole = sharpen(va, vb, [start])[0]
    windowed = sharpen(va, vb, [start], window=120)[0]  # smaller than both maps
    assert_close(whole, truth, b)
    assert_close(windowed, truth, b)
