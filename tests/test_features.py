"""Feature-based local merger: synthetic rooms rotated and shifted by known amounts.

The room and view helpers here are shared by test_correlation.py and test_auto.py.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from remmerg.local_merging.features import FeatureMerger, rigid_ransac
from remmerg.local_merging.local_merger import MergeOptions, MergeResult, get_merger
from remmerg.local_merging.views import map_view
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_grid
from remmerg.maps.transform import Rigid2D

RES = 0.05


def room(kind: str, seed: int = 0, size: int = 240) -> OccupancyGrid:
    """A synthetic building (row 0 = bottom): free inside, walls 2 cells thick, unknown outside.

    kind: "curved" (elliptic hall, arc wall, round pillars), "diagonal" (a block
    with a wing at 35 degrees), "clutter" (a box room full of small obstacles).
    """
    rng = np.random.default_rng(seed)
    inside = np.zeros((size, size), np.uint8)
    walls = np.zeros((size, size), np.uint8)
    c = size // 2
    if kind == "curved":
        cv2.ellipse(inside, (c, c), (100, 70), 15, 0, 360, 1, -1)
        cv2.ellipse(walls, (c, c), (100, 70), 15, 0, 360, 1, 2)
        cv2.ellipse(walls, (c - 20, c + 10), (45, 30), 0, 200, 340, 1, 2)
        for x, y, r in ((c + 50, c - 15, 7), (c - 55, c - 25, 5), (c + 10, c + 40, 4)):
            cv2.circle(walls, (x, y), r, 1, -1)
    elif kind == "diagonal":
        cv2.rectangle(inside, (20, 30), (130, 140), 1, -1)
        wing = cv2.boxPoints(((160, 150), (150, 50), 35)).astype(np.int32)
        cv2.fillPoly(inside, [wing], 1)
        edges = inside - cv2.erode(inside, np.ones((3, 3), np.uint8))
        walls |= edges
        cv2.line(walls, (60, 30), (60, 90), 1, 2)
        cv2.rectangle(walls, (90, 100), (105, 112), 1, -1)
        cv2.circle(walls, (175, 158), 5, 1, -1)
    elif kind == "clutter":
        cv2.rectangle(inside, (15, 15), (size - 16, size - 16), 1, -1)
        cv2.rectangle(walls, (15, 15), (size - 16, size - 16), 1, 2)
        for _ in range(40):
            x, y = rng.integers(30, size - 30, 2)
            w, h = rng.integers(2, 9, 2)
            cv2.rectangle(walls, (int(x), int(y)), (int(x + w), int(y + h)), 1, -1)
    else:
        raise ValueError(kind)
    states = np.full((size, size), UNKNOWN, np.int8)
    states[inside > 0] = FREE
    states[walls > 0] = OCCUPIED
    return OccupancyGrid.from_states(states, RES)


def view(world: OccupancyGrid, pose: Rigid2D, shape: tuple[int, int], res: float = RES,
         origin: Rigid2D | None = None) -> OccupancyGrid:
    """The part of ``world`` a map with frame ``pose`` (its frame in the world) covers."""
    lat = Lattice(shape, res, origin or Rigid2D(-0.5, -0.5, 0.3))
    return warp_grid(world, pose.inverse(), lat)


def make_pair(world: OccupancyGrid, yaw_deg: float, shift: tuple[float, float], *,
              res_b: float = RES) -> tuple[OccupancyGrid, OccupancyGrid, Rigid2D]:
    """Views a and b of ``world`` (b turned by yaw_deg, shifted by ``shift`` metres) and the
    true transform b -> a."""
    n = world.shape[0]
    pa = Rigid2D(0.2, -0.1, 0.1)
    a = view(world, pa, (n - 40, n - 20), origin=Rigid2D(0.0, 0.0, 0.0))
    # b's frame: turned about the room centre, so b still covers most of the room.
    yaw = math.radians(yaw_deg)
    centre = np.array([n / 2, n / 2]) * RES
    rot = Rigid2D(*(centre - Rigid2D(0, 0, yaw).apply(centre)), yaw)
    pb = Rigid2D(shift[0], shift[1], 0.0) @ rot
    cells = int(round((n - 30) * RES / res_b))
    b = view(world, pb, (cells, cells), res=res_b)
    return a, b, pa.inverse() @ pb


def assert_close(t: Rigid2D, truth: Rigid2D, b: OccupancyGrid, cell: float = RES,
                 deg: float = 1.0) -> None:
    """Within ``deg`` degrees, and b's known cells moved by at most ``cell`` (RMS).

    Measured on b's cells, not at b's frame origin: that may lie far from the map,
    where a tenth of a degree moves it by a cell.
    """
    rows, cols = np.nonzero(b.states() != UNKNOWN)
    pts = b.lattice.cell_to_world(rows, cols)
    moved = float(np.sqrt(np.mean(np.sum((t.apply(pts) - truth.apply(pts)) ** 2, axis=1))))
    ang = math.degrees(t.distance(truth)[1])
    assert moved <= cell and ang <= deg, f"got {t}, truth {truth} ({moved / cell:.2f} cells)"


@pytest.mark.parametrize("kind,yaw,shift", [
    ("curved", 37.0, (0.8, -0.4)),
    ("diagonal", -121.0, (-0.5, 0.9)),
    ("clutter", 178.0, (0.3, 0.6)),
])
def test_features_recover_known_transform(kind: str, yaw: float, shift: tuple[float, float]) -> None:
    a, b, truth = make_pair(room(kind), yaw, shift)
    result = get_merger("features").propose(a, b, (), MergeOptions())
    assert result and result.merger == "features"
    assert result.best is not None and result.best.merger == "features"
    assert result.best.score >= 0.95
    assert_close(result.best.transform, truth, b)


def test_features_handle_different_resolutions() -> None:
    a, b, truth = make_pair(room("diagonal"), 63.0, (0.4, 0.2), res_b=2 * RES)
    result = FeatureMerger().propose(a, b)
    assert result.best is not None
    assert_close(result.best.transform, truth, b, cell=2 * RES)


def test_several_hypotheses_best_first() -> None:
    a, b, _ = make_pair(room("curved"), 90.0, (0.0, 0.0))
    result = FeatureMerger().propose(a, b, (), MergeOptions(hset=16))
    scores = [c.score for c in result.candidates]
    assert len(scores) >= 2 and scores == sorted(scores, reverse=True)


def test_rejected_transform_is_not_proposed_again() -> None:
    a, b, truth = make_pair(room("curved"), 37.0, (0.8, -0.4))
    result = FeatureMerger().propose(a, b, [truth], MergeOptions())
    assert all(not c.transform.close_to(truth, dist=1.5 * RES, angle=math.radians(1.5))
               for c in result.candidates)


def test_featureless_map_gives_falsy_result_with_reason() -> None:
    flat = OccupancyGrid.from_states(np.full((120, 120), FREE, np.int8), RES)
    a, _, _ = make_pair(room("clutter"), 10.0, (0.0, 0.0))
    result = FeatureMerger().propose(a, flat)
    assert not result and isinstance(result, MergeResult)
    assert "feature" in result.reason and result.merger == "features"


def test_same_seed_same_candidates() -> None:
    a, b, _ = make_pair(room("diagonal"), 25.0, (0.3, 0.3))
    m = FeatureMerger()
    r1 = m.propose(a, b, (), MergeOptions(seed=7))
    r2 = m.propose(a, b, (), MergeOptions(seed=7))
    assert [c.as_dict() for c in r1.candidates] == [c.as_dict() for c in r2.candidates]


def test_rigid_ransac_finds_two_motions_without_scale() -> None:
    rng = np.random.default_rng(3)
    pb = rng.uniform(0, 200, (60, 2))
    motions = [(0.6, 15.0, -4.0), (-2.0, 120.0, 30.0)]
    pa = np.empty_like(pb)
    for k, (th, tx, ty) in enumerate(motions):
        c, s = math.cos(th), math.sin(th)
        part = slice(30 * k, 30 * (k + 1))
        pa[part] = pb[part] @ np.array([[c, -s], [s, c]]).T + (tx, ty)
    found = rigid_ransac(pa, pb, np.random.default_rng(0), tol=1.0)
    angles = sorted(round(math.atan2(m[1, 0], m[0, 0]), 3) for m, _ in found[:2])
    assert angles == sorted(round(th, 3) for th, _, _ in motions)
    assert all(abs(np.linalg.det(m[:2, :2]) - 1.0) < 1e-9 for m, _ in found)


def test_map_view_resamples_coarser_map_and_keeps_world_positions() -> None:
    states = np.full((10, 10), UNKNOWN, np.int8)
    states[4:6, 4:6] = OCCUPIED
    g = OccupancyGrid.from_states(states, 0.1, Rigid2D(1.0, 2.0, 0.5))
    v = map_view(g, 0.05, pad=2)
    assert v is not None and v.lattice.resolution == 0.05
    rows, cols = np.nonzero(v.states == OCCUPIED)
    assert len(rows) == 16
    centre = v.lattice.cell_to_world(rows.mean(), cols.mean())
    np.testing.assert_allclose(centre, g.lattice.cell_to_world(4.5, 4.5), atol=1e-9)


def test_inlier_counts_match_the_full_residual_table() -> None:
    from remmerg.local_merging.features import _inlier_counts, _residuals

    rng = np.random.default_rng(3)
    for h, n in ((1, 1), (5, 40), (130, 77), (64, 300)):
        hyp = rng.normal(size=(h, 3)) * (1.0, 3.0, 3.0)
        pa, pb = rng.uniform(0, 5, (n, 2)), rng.uniform(0, 5, (n, 2))
        c, s = np.cos(hyp[:, :1]), np.sin(hyp[:, :1])
        x = c * pb[None, :, 0] - s * pb[None, :, 1] + hyp[:, 1:2] - pa[None, :, 0]
        y = s * pb[None, :, 0] + c * pb[None, :, 1] + hyp[:, 2:3] - pa[None, :, 1]
        assert np.array_equal(_residuals(hyp, pa, pb), x * x + y * y)
        assert np.array_equal(_inlier_counts(hyp, pa, pb, 4.0, chunk=16),
                              (x * x + y * y < 4.0).sum(axis=1))


def test_block_any_is_the_blockwise_any() -> None:
    from remmerg.local_merging.views import block_any

    rng = np.random.default_rng(5)
    for f in (1, 2, 3):
        m = rng.random((6 * f, 5 * f)) < 0.1
        assert np.array_equal(block_any(m, f), m.reshape(6, f, 5, f).any(axis=(1, 3)))
