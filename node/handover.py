"""When two sides of a partition meet again: the state hand-over between mergers.

Each side of a split fleet keeps a merger (the one that could no longer see an
active merger took over). When the network heals, both are active; each sees
the other's trees, and the one with the larger id steps down
(:mod:`remmerg.node.designation`). Before that, nothing of its side's evidence
may be lost, so:

* every merger serves its last persisted state on ``remmerg/FLEET/state/ID``
  (a queryable; a stand-by serves the state it was started with or stepped
  down with);
* an active merger that sees another merger -- a tree of another id newer than
  the state it last took from it, or its liveliness token -- asks for that
  state (again, backing off, until it arrives:
  :meth:`~remmerg.node.merge_service.MergeService.state_requests`), merges it with its own (:func:`remmerg.global_merging.state_merge.merge_states`,
  contested hypotheses settled by EvaLIM on the newest maps it holds), adopts
  the result, persists it and publishes a tree at once: it holds every map of
  both sides, with a version above both sides' and a new epoch.

A merger killed during the heal loses nothing it persisted: its state file
holds its side's state, and when it comes back it stands by and hands that
state to the active merger, which merges it in.
"""

from __future__ import annotations

import logging
from typing import Any

from remmerg.codec.state import state_from_bytes
from remmerg.errors import WireFormatError
from remmerg.global_merging.engine import Engine
from remmerg.global_merging.state_merge import contested, evidence, history_by_origin, merge_states

from .persist import MergerSnapshot, snapshot_from_bytes

__all__ = ["engine_state", "inherit", "merged_engine", "rows"]

log = logging.getLogger("remmerg.merger")


def rows(by: dict[str, dict[tuple[str, str], int]]) -> dict[str, list[list[Any]]]:
    """Attempts per origin as msgpack-able rows."""
    return {o: [[x, y, n] for (x, y), n in sorted(c.items())] for o, c in sorted(by.items())}


def engine_state(engine: Engine, origin: str, history_by: dict[str, list[list[Any]]]) -> dict[str, Any]:
    """``engine``'s state with its origin and the attempts it inherited per origin."""
    return {**engine.to_state(), "origin": origin, "history_by": history_by}


def inherit(snap: MergerSnapshot) -> dict[str, list[list[Any]]]:
    """The attempts per origin of a snapshot (a merger resuming another's file
    counts what that one did under that one's id)."""
    state = state_from_bytes(snap.engine)
    state["origin"] = snap.merger_id
    state["history_by"] = dict(snap.extra.get("history_by") or {})
    return rows(history_by_origin(state))


def decode_handover(payload: bytes, fleet: str) -> tuple[MergerSnapshot, dict[str, Any]]:
    """A hand-over: the snapshot and its engine state (validated by building an
    engine from it); ``WireFormatError`` if it is not one of ``fleet``."""
    snap = snapshot_from_bytes(payload, "state hand-over")
    if snap.fleet != fleet:
        raise WireFormatError(f"state hand-over of fleet {snap.fleet!r}")
    state = state_from_bytes(snap.engine)
    Engine.from_state(state)
    history_by = snap.extra.get("history_by") or {}
    if not isinstance(history_by, dict):
        raise WireFormatError("state hand-over: history_by is not a map")
    state["origin"], state["history_by"] = snap.merger_id, history_by
    return snap, state


def merged_engine(mine: dict[str, Any], theirs: dict[str, Any], grids: dict[str, Any],
                  origin: str) -> tuple[Engine, dict[str, list[list[Any]]]]:
    """The engine of ``mine`` merged with ``theirs``, contested hypotheses judged
    on ``grids`` (the newest maps held), and the merged attempts per origin."""
    ids = contested(mine, theirs)
    ev: dict[str, float] = {}
    if ids:
        ev = {**evidence(theirs, grids, ids), **evidence(mine, grids, ids)}
    merged = merge_states(mine, theirs, evidence=ev, origin=origin)
    eng = Engine.from_state(merged)
    return eng, dict(merged.get("history_by") or {})
