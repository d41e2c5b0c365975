"""The designated-merger rules (remmerg.node.designation), without Zenoh: fake clock, fake session."""

from __future__ import annotations

from types import SimpleNamespace

from remmerg.node.designation import Designation, discover, settle

QUIET = 3.0


def test_tokens_of_other_mergers_are_tracked_and_ours_ignored():
    d = Designation("m-b", now=0.0)
    d.on_token("m-b", "put")
    assert d.others == set() and not d.stands_by_at_start(False)
    d.on_token("m-a", "put")
    assert d.others == {"m-a"} and d.stands_by_at_start(False) and not d.left
    d.on_token("m-b", "delete")  # our own token going (a restart) is not a merger leaving
    assert not d.left
    d.on_token("m-a", "delete")
    assert d.others == set() and d.left


def test_alone_a_merger_activates_unless_it_is_a_standby_and_nobody_left():
    d = Designation("m", now=0.0)
    assert d.should_activate(0.0, standby=False, quiet=QUIET)
    assert not d.should_activate(1000.0, standby=True, quiet=QUIET)
    assert d.stands_by_at_start(True)
    d.on_token("other", "put")
    d.on_token("other", "delete")  # the designated merger went: the stand-by takes over
    assert d.should_activate(0.0, standby=True, quiet=QUIET)


def test_election_among_standbys_is_won_by_the_smallest_id_after_the_quiet_period():
    ids = ["m-c", "m-a", "m-b"]
    ds = {i: Designation(i, now=10.0) for i in ids}
    for d in ds.values():
        for other in ids:
            d.on_token(other, "put")
    assert all(d.stands_by_at_start(False) for d in ds.values())  # started together: all wait
    assert not any(d.should_activate(10.0 + QUIET, standby=False, quiet=QUIET) for d in ds.values())
    late = 10.0 + QUIET + 0.5
    assert [i for i, d in ds.items() if d.should_activate(late, standby=False, quiet=QUIET)] == ["m-a"]
    assert not ds["m-a"].should_activate(late, standby=True, quiet=QUIET)  # a configured stand-by waits
    # m-a publishes: the others hear it and keep standing by, however long they wait
    for d in ds.values():
        d.on_tree("m-a", late)
    assert not ds["m-b"].should_activate(late + 1.0, standby=False, quiet=QUIET)
    # ... until m-a's token goes and m-b is the smallest of those left
    ds["m-b"].on_token("m-a", "delete")
    assert ds["m-b"].should_activate(late + QUIET + 1.0, standby=False, quiet=QUIET)
    assert not ds["m-c"].should_activate(late + QUIET + 1.0, standby=False, quiet=QUIET)


def test_our_own_trees_do_not_count_as_another_merger_answering():
    d = Designation("m-a", now=0.0)
    d.on_token("m-b", "put")
    d.on_tree("m-a", 100.0)
    assert d.other_tree_at == 0.0 and d.should_activate(100.0, standby=False, quiet=QUIET)


def test_of_two_active_mergers_the_larger_id_steps_down():
    a, b = Designation("m-a"), Designation("m-b")
    assert b.yields_to("m-a") and not a.yields_to("m-b")
    assert not a.yields_to("m-a")  # our own tree never makes us step down


def test_the_tree_is_probed_once_per_period_and_only_while_others_are_alive():
    d = Designation("m", now=0.0)
    assert not d.probe_due(0.0, 1.0)  # alone: nobody to ask
    d.on_token("n", "put")
    assert d.probe_due(0.0, 1.0)
    assert not d.probe_due(0.5, 1.0)
    assert d.probe_due(1.0, 1.0)
    d.on_token("n", "delete")
    assert not d.probe_due(5.0, 1.0)


def _reply(key: str, payload: bytes = b"") -> SimpleNamespace:
    ok = SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))
    return SimpleNamespace(ok=ok)


class _FakeSession:
    """Answers the two start-up queries as a Zenoh session would (replies with .ok or None)."""

    def __init__(self) -> None:
        self.asked: list[tuple[str, str, float]] = []
        tokens = [_reply("remmerg/f/alive/merger/m-a"), _reply("remmerg/f/alive/robot/r0"),
                  SimpleNamespace(ok=None)]
        self._liveliness = SimpleNamespace(get=lambda sel, timeout: self._ask("token", sel, timeout, tokens))

    def _ask(self, what: str, sel: str, timeout: float, replies: list) -> list:
        self.asked.append((what, sel, timeout))
        return replies

    def liveliness(self) -> SimpleNamespace:
        return self._liveliness

    def get(self, sel: str, timeout: float) -> list:
        return self._ask("tree", sel, timeout, [SimpleNamespace(ok=None), _reply("remmerg/f/tree", b"T")])


def test_discover_hands_every_token_and_tree_answer_to_the_node():
    session, tokens, trees = _FakeSession(), [], []
    discover(session, "f", 0.7, on_token=lambda k, w: tokens.append((k, w)),
             on_tree=lambda k, p: trees.append((k, p)))
    assert session.asked == [("token", "remmerg/f/alive/*/*", 0.7), ("tree", "remmerg/f/tree", 0.7)]
    assert tokens == [("remmerg/f/alive/merger/m-a", "put"), ("remmerg/f/alive/robot/r0", "put")]
    assert trees == [("remmerg/f/tree", b"T")]  # error replies skipped


def test_settle_listens_until_the_deadline_in_short_waits():
    t = [0.0]
    waits: list[float] = []
    drained = []

    def wait(timeout: float) -> bool:
        waits.append(timeout)
        t[0] += timeout
        return False

    settle(wait, lambda: drained.append(t[0]), 0.12, clock=lambda: t[0])
    assert [round(w, 6) for w in waits] == [0.05, 0.05, 0.02]
    assert len(drained) == len(waits)  # whatever arrived in each wait reaches the node
    settle(wait, lambda: drained.append(t[0]), 0.0, clock=lambda: t[0])
    assert len(waits) == 3  # no window: no wait
