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
