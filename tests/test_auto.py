"""auto: several mergers per pair, pooled candidates, the winner's merger recorded."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from test_features import RES, assert_close, make_pair, room

from remmerg.local_merging.auto import AutoMerger, sharpen_best
from remmerg.local_merging.local_merger import (
    Candidate,
    MergeOptions,
    available_mergers,
    get_merger,
)
from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid
from remmerg.maps.transform import Rigid2D


def test_auto_is_registered_with_the_others() -> None:
    names = available_mergers()
    assert {"auto", "features", "correlation"} <= set(names)
    assert "auto" not in AutoMerger().mergers()


def test_auto_records_the_merger_of_the_best_candidate() -> None:
    a, b, truth = make_pair(room("curved"), 33.0, (0.5, 0.5))
    result = get_merger("auto").propose(a, b, (), MergeOptions())
    assert result and result.merger == "auto"
    assert result.best is not None and result.best.merger in AutoMerger().mergers()
    assert_close(result.best.transform, truth, b)
    assert result.stats["ran"] >= 1


def test_auto_pools_every_merger_when_asked() -> None:
    a, b, _ = make_pair(room("diagonal"), -40.0, (0.2, 0.4))
    result = AutoMerger(("features", "correlation"), stop_at_threshold=False).propose(a, b)
    assert {c.merger for c in result.candidates} == {"features", "correlation"}
    assert "time_features" in result.stats and "time_correlation" in result.stats


def test_auto_stops_after_the_first_accepted_merger() -> None:
    a, b, _ = make_pair(room("clutter"), 120.0, (0.3, 0.0))
    result = AutoMerger(("correlation", "features")).propose(a, b)
    assert result.best is not None and result.best.merger == "correlation"
    assert "time_features" not in result.stats


def test_auto_falls_through_to_the_next_merger_and_keeps_reasons() -> None:
    flat = OccupancyGrid.from_states(np.full((100, 100), FREE, np.int8), RES)
    a, _, _ = make_pair(room("clutter"), 0.0, (0.0, 0.0))
    result = AutoMerger(("features", "correlation")).propose(a, flat)
    assert not result
    assert "features:" in result.reason and "correlation:" in result.reason


def test_rejected_transforms_reach_every_merger() -> None:
    a, b, truth = make_pair(room("curved"), 33.0, (0.5, 0.5))
    result = AutoMerger(("features", "correlation")).propose(a, b, [truth], MergeOptions())
    assert all(not c.transform.close_to(truth, dist=1.5 * RES, angle=math.radians(1.5))
               for c in result.candidates)


def test_auto_is_deterministic_with_a_seed() -> None:
    a, b, _ = make_pair(room("diagonal"), 75.0, (0.1, -0.3))
    r1 = get_merger("auto").propose(a, b, (), MergeOptions(seed=3))
    r2 = get_merger("auto").propose(a, b, (), MergeOptions(seed=3))
    assert [(c.as_dict(), c.merger) for c in r1.candidates] == \
        [(c.as_dict(), c.merger) for c in r2.candidates]


def test_spent_time_budget_runs_only_the_first_merger() -> None:
    a, b, _ = make_pair(room("curved"), 200.0, (0.0, 0.0))
    result = AutoMerger(("features", "correlation"), stop_at_threshold=False).propose(
        a, b, (), MergeOptions(time_budget=1e-9))
    assert result.stats["ran"] == 1.0


def test_trusted_result_below_threshold_ends_the_search() -> None:
    a, b, _ = make_pair(room("clutter"), 50.0, (0.2, 0.1))
    states = b.states()
    free = np.flatnonzero(states == FREE)
    states.flat[free[::40]] = OCCUPIED  # speckle: no transform scores 1.0 any more
    b = OccupancyGrid.from_states(states, b.resolution, b.origin)
    strict = MergeOptions(threshold=1.0)  # nothing is accepted, so only trust can stop
    trusting = AutoMerger(("features", "correlation"), trust={"features": ("inliers", 5.0)})
    r1 = trusting.propose(a, b, (), strict)
    assert r1.stats["ran"] == 1.0 and r1.best is not None and r1.best.merger == "features"
    r2 = AutoMerger(("features", "correlation"), trust={}).propose(a, b, (), strict)
    assert r2.stats["ran"] == 2.0


def test_two_mergers_that_agree_end_the_search() -> None:
    a, b, _ = make_pair(room("clutter"), 50.0, (0.2, 0.1))
    states = b.states()
    free = np.flatnonzero(states == FREE)
    states.flat[free[::40]] = OCCUPIED
    b = OccupancyGrid.from_states(states, b.resolution, b.origin)
    strict = MergeOptions(threshold=1.0)
    # The same deterministic merger twice agrees with itself: the third never runs.
    result = AutoMerger(("features", "features", "correlation"), trust={}).propose(a, b, (), strict)
    assert result.stats["ran"] == 2.0 and "time_correlation" not in result.stats


def _offset_candidate(a: OccupancyGrid, b: OccupancyGrid, truth: Rigid2D) -> Candidate:
    """The truth moved by 2 cells and 0.8 degrees, scored by EvaLIM."""
    off = Rigid2D(2 * RES, -RES, math.radians(0.8)) @ truth
    return Candidate.scored(off, MergeOptions().evaluator(a, b).evaluate(off), "features")


def test_sharpen_best_moves_the_best_onto_the_walls() -> None:
    a, b, truth = make_pair(room("curved"), 33.0, (0.5, 0.5))
    cand = _offset_candidate(a, b, truth)
    other = replace(cand, score=cand.score - 0.2, transform=Rigid2D(1.0, 1.0, 1.0))
    out = sharpen_best(a, b, [other, cand], MergeOptions(), floor=0.0, ceiling=1.01)
    assert out[0] == other  # only the best is touched
    assert out[1].merger == "features" and out[1].transform != cand.transform
    assert_close(out[1].transform, truth, b)
    assert out[1].score == MergeOptions().evaluator(a, b).evaluate(out[1].transform).score


def test_sharpen_best_keeps_the_best_below_the_floor_or_when_evalim_drops() -> None:
    a, b, truth = make_pair(room("curved"), 33.0, (0.5, 0.5))
    cand = _offset_candidate(a, b, truth)
    assert sharpen_best(a, b, [cand], MergeOptions(), floor=cand.score + 0.01) == [cand]
    # A margin below zero asks EvaLIM to gain more than 1: the original stays.
    assert sharpen_best(a, b, [cand], MergeOptions(), margin=-1.0, floor=0.0,
                        ceiling=1.01) == [cand]


def test_auto_without_sharpening_returns_its_members_poses() -> None:
    a, b, _ = make_pair(room("diagonal"), 75.0, (0.1, -0.3))
    plain = AutoMerger(("features",), sharpen_margin=None).propose(a, b)
    alone = get_merger("features").propose(a, b)
    assert [c.as_dict() for c in plain.candidates] == [c.as_dict() for c in alone.candidates]
    assert "time_sharpen" not in plain.stats


def test_default_auto_runs_features_then_hough_and_correlation_only_on_request() -> None:
    names = AutoMerger().mergers()
    assert names[:2] == ["features", "hough"] and "correlation" not in names
    assert AutoMerger(("features", "hough", "correlation")).mergers()[-1] == "correlation"


def test_features_result_that_sharpened_itself_is_not_sharpened_again() -> None:
    a, b, _ = make_pair(room("curved"), 33.0, (0.5, 0.5))
    alone = get_merger("features").propose(a, b)
    assert alone.stats.get("sharpened") == 1.0  # a small map: features sharpens it
    result = AutoMerger(("features",)).propose(a, b)
    assert "time_sharpen" not in result.stats
    assert [c.as_dict() for c in result.candidates] == [c.as_dict() for c in alone.candidates]


def test_sharpen_best_leaves_a_best_at_the_ceiling_alone() -> None:
    a, b, truth = make_pair(room("curved"), 33.0, (0.5, 0.5))
    cand = _offset_candidate(a, b, truth)
    assert sharpen_best(a, b, [cand], MergeOptions(), floor=0.0, ceiling=cand.score) == [cand]


def test_a_best_that_sharpening_drops_below_the_threshold_does_not_stop_auto(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import remmerg.local_merging.auto as auto_module

    a, b, _ = make_pair(room("clutter"), 120.0, (0.3, 0.0))
    first = get_merger("correlation").propose(a, b)
    assert first.best is not None
    opts = MergeOptions(threshold=first.best.score - 0.01)
    order = ("correlation", "features")
    assert AutoMerger(order, trust={}).propose(a, b, (), opts).stats["ran"] == 1.0

    def lowered(a: OccupancyGrid, b: OccupancyGrid, pool: list[Candidate], options: MergeOptions,
                margin: float) -> list[Candidate]:
        top = max(pool, key=lambda c: c.score)
        return [replace(c, score=c.score - 0.02) if c is top else c for c in pool]

    monkeypatch.setattr(auto_module, "sharpen_best", lowered)
    result = AutoMerger(order, trust={}).propose(a, b, (), opts)
    assert result.stats["ran"] == 2.0 and "time_features" in result.stats


def test_auto_builds_hough_without_its_chamfer_polish_and_members_override() -> None:
    from remmerg.local_merging.auto import DEFAULT_MEMBERS
    from remmerg.local_merging.hough import HoughMerger

    member = DEFAULT_MEMBERS["hough"]()
    assert isinstance(member, HoughMerger) and member.params.refine_iterations == 0
    built: list[str] = []

    def counting() -> HoughMerger:
        built.append("hough")
        return HoughMerger()

    a, b, truth = make_pair(room("clutter"), 50.0, (0.2, 0.1))
    result = AutoMerger(("hough",), members={"hough": counting}).propose(a, b)
    assert built == ["hough"]
    assert result.best is not None and result.best.merger == "hough"
    assert_close(result.best.transform, truth, b)
    # The default auto's Hough member, unpolished, still places the pair: auto
    # sharpens the pooled best itself.
    result = AutoMerger(("hough",)).propose(a, b)
    assert result.best is not None and result.best.merger == "hough"
    assert_close(result.best.transform, truth, b)
