"""The rule's second opinion computed ahead gives the verdict computed after."""

from __future__ import annotations

import numpy as np
from remmerg.tools.second_opinion import ahead

from remmerg.local_merging.acceptance import AcceptRule, judge
from remmerg.local_merging.local_merger import MergeOptions, get_merger, merger_factory
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.world import generate_rooms


def test_ahead_gives_the_same_verdict_and_restores_the_registry():
    s = generate_rooms(5, rows=2, cols=3, resolution=0.1, boxes=4).states()
    w = s.shape[1]
    a = OccupancyGrid.from_states(s[:, : int(0.7 * w)].copy(), 0.1)
    b = OccupancyGrid.from_states(np.rot90(s[:, int(0.3 * w):], 1).copy(), 0.1,
                                  Rigid2D(1.0, 2.0, 0.2))
    opts = MergeOptions()
    before = merger_factory("hough")
    res = get_merger("features").propose(a, b, (), opts)
    plain = judge(a, b, res, AcceptRule(), options=opts)
    with ahead(["hough"], a, b, opts):
        early = judge(a, b, res, AcceptRule(), options=opts)
        other = get_merger("hough").propose(b, a, (), opts)  # not the known request
    assert early == plain
    assert other.candidates == get_merger("hough").propose(b, a, (), opts).candidates
    assert merger_factory("hough") is before


def test_a_slot_not_started_is_computed_by_its_caller():
    from remmerg.tools.second_opinion import _Slot

    from remmerg.local_merging.local_merger import MergeResult

    fresh = _Slot()
    assert fresh.take() is None and not fresh.start()  # claimed by the caller: the thread skips it
    done = _Slot()
    assert done.start()
    done.finish(MergeResult((), "x"))
    assert done.take() == MergeResult((), "x")
    failed = _Slot()
    assert failed.start()
    failed.finish(None, ValueError("boom"))
    try:
        failed.take()
    except ValueError as exc:
        assert str(exc) == "boom"
    else:
        raise AssertionError("the thread's exception is re-raised")
    gone = _Slot()
    gone.cancel()
    assert gone.take() is None and not gone.start()
