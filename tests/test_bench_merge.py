"""tools/bench merge: the largest set of maps placed right relative to each other."""

from __future__ import annotations

from remmerg.tools.judging import largest_connected


def test_a_wrong_link_does_not_join_its_sides():
    names = ["r0", "r1", "r2", "r3", "r4"]
    # r0-r1-r2 joined by right hypotheses; r3 joined to them only by a wrong one
    # (left out of the links); r4 alone.
    assert largest_connected(names, [("r0", "r1"), ("r1", "r2")]) == 3
    assert largest_connected(names, []) == 1
    assert largest_connected(names, [("r0", "r1"), ("r3", "r4")]) == 2
    assert largest_connected([], []) == 0


def test_the_decidable_ceiling_counts_what_the_rule_would_take_from_the_truth():
    # Two robots in the same room, one frame 3 m from the other's, and a third map
    # of another place: the first pair is decidable when the room has a cupboard on
    # one side only, and not when the room looks the same after a half-turn (the
    # truth has a rival as good: no rule on the pair can take it).
    from types import SimpleNamespace

    from remmerg.tools.benchmarks.merge import decidable_ceiling

    from remmerg.global_merging.engine_params import EngineParams
    from remmerg.maps.transform import Rigid2D
    from tests.test_rivals import asymmetric_room, symmetric_room, window

    truth = {"r0": Rigid2D.identity(), "r1": Rigid2D(3.0, 0.0, 0.0), "r2": Rigid2D(900.0, 0.0, 0.0)}
    for world, decidable, why in ((asymmetric_room(), 2, {}), (symmetric_room(), 1, {"ambiguous": 1})):
        maps = {"r0": window(world, 0, 80), "r1": window(world, 0, 80, frame_x=3.0),
                "r2": window(asymmetric_room(), 0, 80)}
        fleet = SimpleNamespace(maps=maps, truth=truth)
        assert decidable_ceiling(fleet, EngineParams(merger="hough")) == (decidable, why)
