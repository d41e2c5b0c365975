"""Which merger of a fleet is the designated one: liveliness, discovery, election.

Every merger declares ``remmerg/FLEET/alive/merger/ID``. A merger that finds
another merger's token at start (or is started with ``--standby``) stands by: it
keeps the latest maps but neither iterates, persists nor publishes. When no
other merger is alive any more it takes over. Mergers that start together all
see each other's tokens and stand by; they ask for the tree every ``--discover``
seconds (only an active merger answers), and when none answered or published for
``quiet`` seconds the one with the smallest id takes over. Should two be active
at once anyway (a partition that heals), each sees the other's trees and the one
with the larger id steps down.

:class:`Designation` holds that state and decides; it knows nothing of Zenoh
and takes the time as an argument, so tests drive it with a fake clock.
:func:`discover` and :func:`settle` are the start-up window; they use a session
and a mailbox they are given (duck-typed), never import zenoh themselves.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from remmerg.codec.keys import alive_key, tree_key

__all__ = ["Designation", "discover", "settle"]

log = logging.getLogger("remmerg.merger")


class Designation:
    """What one merger knows of the others, and the rules that make it active.

    Parameters
    ----------
    merger_id
        This merger's id (compared as strings: the smallest id wins elections).
    now
        The monotonic time at start; the quiet period of the election counts
        from it.
    """

    def __init__(self, merger_id: str, *, now: float | None = None) -> None:
        self.merger_id = merger_id
        self.others: set[str] = set()  # ids of the other mergers whose token is alive
        self.left = False  # a merger token went away since we started
        #: when a tree of another merger last arrived (quiet counts from the start)
        self.other_tree_at = time.monotonic() if now is None else now
        self._next_probe = float("-inf")

    def on_token(self, node_id: str, what: str) -> None:
        """A merger's liveliness token appeared (``"put"``) or went (``"delete"``)."""
        if node_id == self.merger_id:
            return  # our own token
        if what == "put":
            self.others.add(node_id)
        else:
            self.others.discard(node_id)
            self.left = True
        log.info("merger %s %s", node_id, "alive" if what == "put" else "gone")

    def on_tree(self, merger_id: str, now: float) -> None:
        """A tree message of ``merger_id`` arrived (ours are ignored)."""
        if merger_id != self.merger_id:
            self.other_tree_at = now

    def yields_to(self, merger_id: str) -> bool:
        """Whether an active merger steps down on seeing ``merger_id`` active too."""
        return merger_id != self.merger_id and merger_id < self.merger_id

    def stands_by_at_start(self, standby: bool) -> bool:
        """Whether to stand by after the start-up window (another merger seen, or told to)."""
        return bool(self.others) or standby

    def should_activate(self, now: float, *, standby: bool, quiet: float) -> bool:
        """Whether a merger that is not active should take over at ``now``.

        With no other merger alive: yes (a ``--standby`` one only after a merger
        left). With others alive but none answering or publishing trees for
        ``quiet`` seconds (they all stand by, e.g. they started together): the one
        with the smallest id does.
        """
        if not self.others:
            return not standby or self.left
        return (not standby and now - self.other_tree_at > quiet
                and self.merger_id < min(self.others))

    def probe_due(self, now: float, period: float) -> bool:
        """Whether to ask for the tree now (every ``period`` s while others are alive).

        Active mergers answer tree queries, stand-bys do not: the answers say who
        is active. An active merger asks too, so two that became active while they
        could not see each other learn of each other even when neither has a new
        tree to publish, and the larger id steps down.
        """
        if not self.others or now < self._next_probe:
            return False
        self._next_probe = now + period
        return True


def discover(session: Any, fleet: str, timeout: float, *,
             on_token: Callable[[str, str], Any], on_tree: Callable[[str, bytes], Any]) -> None:
    """Ask once for every liveliness token and the latest tree of ``fleet``.

    ``on_token(key, "put")`` is called for each token (robots' too) and
    ``on_tree(key, payload)`` for each tree answer; each query waits at most
    ``timeout`` seconds.
    """
    for reply in session.liveliness().get(alive_key(fleet), timeout=timeout):
        if reply.ok is not None:
            on_token(str(reply.ok.key_expr), "put")
    for reply in session.get(tree_key(fleet), timeout=timeout):
        if reply.ok is not None:
            on_tree(str(reply.ok.key_expr), reply.ok.payload.to_bytes())


def settle(wait: Callable[[float], Any], drain: Callable[[], None], seconds: float, *,
           clock: Callable[[], float] = time.monotonic) -> None:
    """Listen for ``seconds`` after declaring our token, before choosing a role.

    The one-shot liveliness query of :func:`discover` can miss a merger that
    declared its token at the same moment; the history subscriber sees it within
    this window, so mergers started together all stand by and then elect the
    smallest id, while a merger started later finds the active one and stands by.
    ``wait(timeout)`` blocks until something arrives (e.g. ``Mailbox.wait``);
    ``drain()`` hands what arrived to the node.
    """
    deadline = clock() + seconds
    while (left := deadline - clock()) > 0:
        wait(min(left, 0.05))
        drain()
