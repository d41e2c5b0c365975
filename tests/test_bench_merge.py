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


def _rooms_fleet(world):
    from types import SimpleNamespace

    from remmerg.maps.transform import Rigid2D
    from tests.test_rivals import asymmetric_room, window

    truth = {"r0": Rigid2D.identity(), "r1": Rigid2D(3.0, 0.0, 0.0), "r2": Rigid2D(900.0, 0.0, 0.0)}
    maps = {"r0": window(world, 0, 80), "r1": window(world, 0, 80, frame_x=3.0),
            "r2": window(asymmetric_room(), 0, 80)}
    return SimpleNamespace(maps=maps, truth=truth)


def test_the_fleet_decidable_ceiling_agrees_with_the_pairs_on_two_maps():
    # With one pair to judge there is no group to help: the same figures as the
    # decidable ceiling, why included.
    from remmerg.tools.benchmarks.ceilings import fleet_decidable_ceiling

    from remmerg.global_merging.engine_params import EngineParams
    from tests.test_rivals import asymmetric_room, symmetric_room

    params = EngineParams(merger="hough")
    assert fleet_decidable_ceiling(_rooms_fleet(asymmetric_room()), params) == (2, {})
    assert fleet_decidable_ceiling(_rooms_fleet(symmetric_room()), params) == (1, {"ambiguous": 1})


def test_a_group_rendered_at_the_truth_can_take_a_map_no_pair_takes(monkeypatch):
    # Three robots in one room. The rule (faked) takes r0 + r1 as a pair, and r2
    # with neither map alone ("thin"); judged against the render of r0 and r1 at
    # their true poses it takes r2 when `group_ok`, with the reference area per
    # contributing map. The join is tried once r0 and r1 are joined.
    from types import SimpleNamespace

    from remmerg.tools.benchmarks import ceilings

    from remmerg.global_merging.engine_params import EngineParams
    from remmerg.local_merging.acceptance import Verdict, known_area
    from remmerg.maps.transform import Rigid2D
    from tests.test_rivals import asymmetric_room, window

    world = asymmetric_room()
    maps = {n: window(world, 0, 80, frame_x=x) for n, x in (("r0", 0.0), ("r1", 1.0), ("r2", 2.0))}
    fleet = SimpleNamespace(maps=maps, truth={n: Rigid2D(x, 0.0, 0.0) for n, x in
                                              (("r0", 0.0), ("r1", 1.0), ("r2", 2.0))})
    seen = []
    for group_ok, expected in ((True, (3, {})), (False, (2, {"thin": 1}))):
        def fake(a, b, truth, params, evaluate=None, reference_area=None, group_ok=group_ok):
            grouped = not any(a is g for g in maps.values())
            if reference_area is not None:
                seen.append((grouped, reference_area))
            pair = a is maps["r0"] and b is maps["r1"]
            ok = pair or (reference_area is not None and group_ok)
            return Verdict(ok, 0.99, 0.95, refusal="" if ok else "overlap 12 % of the smaller map < 20 %"), 0.99
        monkeypatch.setattr(ceilings, "truth_verdict", fake)
        assert ceilings.fleet_decidable_ceiling(fleet, EngineParams(merger="hough")) == expected
    # Every group judgement was of a render (not a lone map), measured against one
    # map's area.
    assert seen and all(g and area == known_area(maps["r0"]) for g, area in seen)
