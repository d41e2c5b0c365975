"""The merge service's logic, free of Zenoh: feed it payloads, ask it for tree messages.

The *merge service* is the fleet's process that runs ReMMerg (the ``remmerg merger``
command, liveliness role ``merger``); a *local merger* is one of the algorithms it
runs on a pair of maps (:mod:`remmerg.local_merging`, ``--merger NAME``).

:class:`MergeService` is what ``remmerg merger`` (:mod:`remmerg.node.merge_service_process`) runs
on its main thread: it validates map, tree and liveliness messages, holds the
latest map of every robot, runs engine iterations, builds the versioned tree
messages and keeps the state file. Tests drive it in-process.

Inside an iteration the node keeps reading its mailbox (through :attr:`poll`,
called from the engine's progress callback and from its ``should_stop`` hook, when
the engine has that): a new map version is stored and served at once, and given
to the engine when the iteration ends, so the next iteration starts with it.
"""

from __future__ import annotations

import inspect
import json
import logging
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from remmerg.codec.keys import check_chunk
from remmerg.codec.wire import decode_map, decode_tree, encode_tree
from remmerg.errors import WireFormatError

from .designation import Designation
from .persist import MergerStateFile

__all__ = ["MergeService", "EVENTS_IN_TREE"]

log = logging.getLogger("remmerg.merger")

EVENTS_IN_TREE = 50
#: A state request that got no hand-over is repeated after ``period * 2**k`` s
#: (k = 0, 1, ...), at most this many periods apart, until one arrives.
STATE_RETRY_PERIODS = 8
#: How many ids of dropped rejected entries the status lists (the latest ones).
DROPPED_IN_STATUS = 100


class MergeService:
    """The merge service's logic, free of Zenoh: feed it payloads, ask it for tree messages.

The *merge service* is the fleet's process that runs ReMMerg (the ``remmerg merger``
command, liveliness role ``merger``); a *local merger* is one of the algorithms it
runs on a pair of maps (:mod:`remmerg.local_merging`, ``--merger NAME``).

    Parameters
    ----------
    fleet, merger_id
        Key chunks naming the fleet and this merger.
    params
        Engine parameters (``EngineParams`` field names) for a fresh start.
    state
        The state file; resumed from when it exists.
    map_wait
        Seconds a new map version may wait for the running iteration before it is
        asked to stop (only with an engine that has the ``should_stop`` hook).
    """

    def __init__(self, fleet: str, merger_id: str, *, params: dict[str, Any] | None = None,
                 state: Path | None = None, t_max: float = 1.0, idle: float = 5.0,
                 map_wait: float = 0.25) -> None:
        from remmerg.global_merging.engine import Engine, EngineParams

        self.fleet, self.merger_id = check_chunk(fleet, "fleet"), check_chunk(merger_id, "merger id")
        self.state_path, self.t_max, self.idle, self.map_wait = state, t_max, idle, map_wait
        self.store = MergerStateFile(state, self.fleet, self.merger_id)
        self.designation = Designation(self.merger_id)
        self._fresh = lambda: Engine(EngineParams.from_dict(params or {}))
        self.engine = self._fresh()
        self.epoch, self.version = 0, 0
        self.active = False
        self.alive: set[str] = set()
        self.id_conflicts = 0  # trees published by another process under our id
        self.maps: dict[str, Any] = {}  # robot -> latest MapMessage
        #: robot -> latest valid map payload; replaced (copy on write), never mutated,
        #: because the queryable thread reads it
        self.raw_maps: dict[str, bytes] = {}
        self.malformed, self.iterations, self.iteration_errors = 0, 0, 0
        self.overflow = 0  # samples the mailbox dropped under a flood
        self.iter_seconds = 0.0
        self.max_seen = 0
        self.latest: bytes | None = None  # read by the queryable thread
        self.events: deque[dict[str, Any]] = deque(maxlen=EVENTS_IN_TREE)
        self._dirty = True
        self._last_iter = -1e18
        self._published_body: Any = None
        #: called with every tree message published in the middle of an iteration
        #: (after re-evaluation, after each accepted merge); the run loop puts it
        self.publish: Any = None
        #: called inside an iteration to hand the mailbox's contents to the node
        #: (``on_map`` then defers new versions to the next iteration); set by the run loop
        self.poll: Callable[[], None] | None = None
        self.partial_trees, self.stopped_early = 0, 0  # stopped_early: should_stop said yes
        self.attempts = 0  # merge attempts ("propose" events) of all iterations
        self._live: list[Any] = []  # events of the running iteration so far
        self._iterating = False
        self._deferred: dict[str, float] = {}  # robot -> when its new version arrived
        self.fresh_maps = False  # new versions given to the engine since the last iteration
        #: attempts per origin inherited from other mergers (remmerg.node.handover)
        self.history_by: dict[str, list[list[Any]]] = dict(self.store.extra.get("history_by") or {})
        #: other merger -> (epoch, version) of its state we merged last; wanted: to ask for
        self.absorbed: dict[str, tuple[int, int]] = {}
        #: merger id -> when to ask (again) for its state; asked until a hand-over arrives
        self._want_state: dict[str, float] = {}
        self._state_asks: dict[str, int] = {}  # merger id -> requests without a hand-over yet
        #: hand-overs that arrived inside an iteration, merged after it
        self.stashed_states: list[tuple[str, bytes]] = []
        self.handovers, self.heal_seconds = 0, 0.0
        #: ids of rejected entries the engine dropped (a component was deleted, thesis
        #: 3.2.2 scenario 3, or the per-pair cap of proposals), the latest ``DROPPED_IN_STATUS``
        self.dropped: deque[str] = deque(maxlen=DROPPED_IN_STATUS)
        #: where the engine's local merges are computed (a RemoteProposer farms them
        #: out to workers); None keeps the engine's own
        self.proposer: Any = None
        #: returns freed heap pages once the merger is idle (remmerg.node.memory.Trimmer); the
        #: process sets it, None in tests and tools that drive the service in-process
        self.trimmer: Any = None

    # -- designation (the rules live in remmerg.node.designation) -----------------
    @property
    def mergers(self) -> set[str]:
        """Ids of the other mergers whose liveliness token is alive."""
        return self.designation.others

    @property
    def merger_left(self) -> bool:
        """Whether a merger token went away since we started."""
        return self.designation.left

    @property
    def other_tree_at(self) -> float:
        """When a tree of another merger last arrived (monotonic)."""
        return self.designation.other_tree_at

    def should_activate(self, now: float, *, standby: bool, quiet: float) -> bool:
        """Whether this merger, if not active, takes over now (:meth:`Designation.should_activate`)."""
        return not self.active and self.designation.should_activate(now, standby=standby, quiet=quiet)

    # -- inputs -------------------------------------------------------------
    def _bad(self, key: str, exc: Exception) -> None:
        self.malformed += 1
        if self.malformed <= 10 or self.malformed % 100 == 0:
            log.warning("malformed message #%d on %s dropped: %s", self.malformed, key, exc)

    def on_map(self, key: str, payload: bytes) -> bool:
        """A map message from ``key``; True when it is a new version.

        During an iteration (from :attr:`poll`) the new version is stored and served
        at once but given to the engine when the iteration ends.
        """
        try:
            msg = decode_map(payload)
            if msg.fleet != self.fleet or key.rsplit("/", 1)[-1] != msg.robot:
                raise WireFormatError(f"map of {msg.fleet}/{msg.robot} on the wrong key")
        except WireFormatError as exc:
            self._bad(key, exc)
            return False
        old = self.maps.get(msg.robot)
        if old is not None and msg.version <= old.version:
            return False
        self.maps[msg.robot] = msg
        self.raw_maps = {**self.raw_maps, msg.robot: payload}
        if self._iterating:
            self._deferred.setdefault(msg.robot, time.monotonic())
        elif self.active:
            self._feed(msg.robot)
        return True

    def _feed(self, robot: str) -> None:
        msg = self.maps[robot]
        if self.engine.update_map(robot, msg.grid, msg.version):
            self._dirty = self.fresh_maps = True

    def on_tree(self, key: str, payload: bytes) -> None:
        """A tree message (ours come back too): track versions, resolve two active mergers."""
        try:
            t = decode_tree(payload)
            if t.fleet != self.fleet:
                raise WireFormatError(f"tree of fleet {t.fleet!r}")
        except WireFormatError as exc:
            self._bad(key, exc)
            return
        self.max_seen = max(self.max_seen, t.version)
        self.designation.on_tree(t.merger_id, time.monotonic())
        if t.merger_id == self.merger_id and self.active and t.epoch > self.epoch:
            self.id_conflicts += 1  # not ours: we never published that epoch
            if self.id_conflicts <= 3:
                log.error("another merger publishes as %r (epoch %d, ours %d): give every "
                          "merger its own --id", t.merger_id, t.epoch, self.epoch)
        if self.active and self.designation.yields_to(t.merger_id):
            log.warning("merger %s is active too; %s steps down and stands by (its state "
                        "stays on its hand-over queryable)", t.merger_id, self.merger_id)
            self.active = False
        elif (self.active and t.merger_id != self.merger_id
              and (t.epoch, t.version) > self.absorbed.get(t.merger_id, (-1, -1))):
            self._want_state.setdefault(t.merger_id, float("-inf"))

    def on_liveliness(self, key: str, what: str) -> str | None:
        """A token appeared or went; returns a robot whose map should be queried."""
        parts = key.split("/")
        if len(parts) != 5 or parts[2] != "alive":
            return None
        role, node_id = parts[3], parts[4]
        if role == "merger":
            self.designation.on_token(node_id, what)
            if what == "put" and node_id != self.merger_id:
                # it may hold evidence: ask now (again, if it was asked before it went)
                self._want_state[node_id] = float("-inf")
                self._state_asks.pop(node_id, None)
            return None
        if role != "robot":
            return None
        if what == "put":
            self.alive.add(node_id)
        else:
            self.alive.discard(node_id)
        log.info("robot %s %s", node_id, "alive" if what == "put" else "gone")
        self._dirty = True
        return node_id if what == "put" else None

    def activate(self) -> None:
        """Become the designated merger: resume from the state file, feed the maps."""
        snap = self.store.load()
        if snap is not None:
            from remmerg.codec.state import unpack_state

            from .handover import inherit

            self.engine = unpack_state(snap.engine)
            self.history_by = inherit(snap) if snap.merger_id != self.merger_id else \
                dict(snap.extra.get("history_by") or {})
            self.epoch, self.version = snap.epoch + 1, snap.version
            log.info("resumed from %s: epoch %d, version %d, %d hypotheses, %d rejected",
                     self.state_path, self.epoch, self.version, len(self.engine.tree.hypotheses),
                     len(self.engine.rejected))
        else:
            self.epoch = max(self.epoch, 0) + 1
        self.version = max(self.version, self.max_seen)
        for robot, msg in self.maps.items():
            self.engine.update_map(robot, msg.grid, msg.version)
        self.active, self._dirty = True, True
        if self.store.good is None:
            self.persist()  # a state to reserve versions against from the first tree on
        log.info("merger %s is the designated merger of fleet %s (epoch %d)",
                 self.merger_id, self.fleet, self.epoch)

    # -- the iteration -------------------------------------------------------
    def _on_progress(self, events: list[Any]) -> None:
        """Engine progress inside an iteration (after re-evaluation, after each accept)."""
        self._live = events
        if self.poll is not None:
            self.poll()
        self._publish_partial()

    def _should_stop(self) -> bool:
        """The engine's ``should_stop`` hook: a new map waited ``map_wait`` s, or we stepped down."""
        if self.poll is not None:
            self.poll()
        stop = not self.active or (bool(self._deferred) and
                                   time.monotonic() - min(self._deferred.values()) >= self.map_wait)
        self.stopped_early += stop
        return stop

    def _hooks(self) -> dict[str, Any]:
        """Keyword arguments of ``engine.iterate``: progress, and should_stop if it has it."""
        kw: dict[str, Any] = {}
        if self.publish is not None or self.poll is not None:
            kw["progress"] = self._on_progress
        if self.poll is not None and _accepts(self.engine.iterate, "should_stop"):
            kw["should_stop"] = self._should_stop
        return kw

    def _publish_partial(self) -> None:
        """A tree of the running iteration's state, if it changed and a publisher is set.

        Its version is reserved in the state file first (with the last complete
        engine state), so a merger killed now still resumes above it.
        """
        if self.publish is None or not self.active:
            return
        summary = self.engine.summary()
        if not self._advance(summary):
            return
        self.store.reserve(self.epoch, self.version)
        extra = [_event_dict(e) for e in list(self._live)[-EVENTS_IN_TREE:]]
        self.latest = self.tree_message(summary, extra)
        self.partial_trees += 1
        self.publish(self.latest)

    def _advance(self, summary: dict[str, Any]) -> bool:
        """Bump the version when the published content changes; True then."""
        body = (summary["hypotheses"], summary["roots"], summary["rejected"], summary["maps"],
                self.engine.map_versions(), sorted(self.alive), self.engine.history.to_list())
        if body == self._published_body:
            return False
        self._published_body = body
        self.version = max(self.version, self.max_seen) + 1
        return True

    def step(self, now: float) -> bytes | None:
        """One iteration when there is work; the tree message to publish, if it changed."""
        if not self.active:
            return None
        if not self._dirty and now - self._last_iter < self.idle:
            return None
        events = self._iterate(now)
        if events is None or not self.active:
            return None  # failed, or stepped down meanwhile: the other merger publishes
        for e in events:
            self.events.append(_event_dict(e))
            self.attempts += e.kind == "propose"
            if e.kind in ("accept", "delete", "reject", "drop"):
                log.info("%s", e.line())
            if e.kind == "drop":
                self.dropped.append(e.hypothesis)
        summary = self.engine.summary()
        changed = self._advance(summary)
        self.persist()
        if not changed:
            return None
        self.latest = self.tree_message(summary)
        return self.latest

    def _iterate(self, now: float) -> list[Any] | None:
        """Run the engine once; its events, or None when it raised (state restored)."""
        t0 = time.process_time()
        self._iterating, self._dirty, self.fresh_maps = True, False, False
        if self.proposer is not None:
            self.engine.proposer = self.proposer  # engines are replaced on resume and recovery
        try:
            events = self.engine.iterate(self.t_max, **self._hooks())
        except Exception:  # noqa: BLE001 - a bug in one local merge must not stop the fleet
            self._iterating = False
            self._recover(now)
            return None
        finally:
            self._live = []
        self._iterating = False
        self.iter_seconds = time.process_time() - t0
        self.iterations += 1
        self._last_iter = now
        # Anything but re-evaluations means the engine moved: more attempts may be due.
        self._dirty = self._dirty or any(e.kind != "evaluate" for e in events)
        self._take_deferred()
        return events

    def _take_deferred(self) -> None:
        """Give the engine the map versions that arrived during the iteration."""
        deferred, self._deferred = self._deferred, {}
        if self.active:
            for robot in deferred:
                self._feed(robot)

    def _recover(self, now: float) -> None:
        """An iteration raised: back to the last good state, wait for new data."""
        self.iteration_errors += 1
        if self.iteration_errors <= 3 or self.iteration_errors % 100 == 0:
            log.exception("iteration failed (#%d); state restored to the last good one, "
                          "retrying when new map data arrives", self.iteration_errors)
        from remmerg.codec.state import unpack_state

        good = self.store.good
        self.engine = unpack_state(good) if good is not None else self._fresh()
        for robot, msg in self.maps.items():
            self.engine.update_map(robot, msg.grid, msg.version)
        # maps that arrived during the failed iteration are new data: retry for them
        self._dirty, self._last_iter, self._deferred = bool(self._deferred), now, {}

    def tree_message(self, summary: dict[str, Any], extra: list[dict[str, Any]] | None = None) -> bytes:
        """The tree message of the current state (``extra``: events not yet in the log)."""
        e = self.engine
        history = [{"left": a, "right": b, "attempts": int(n)} for a, b, n, *_ in e.history.to_list()]
        stats = {"iteration": e.iteration, "iter_seconds": round(self.iter_seconds, 6),
                 "malformed": self.malformed, "iteration_errors": self.iteration_errors, "maps_held": len(e.grids),
                 "t_lok": e.t_lok, "hypotheses": len(summary["hypotheses"])}
        return encode_tree(fleet=self.fleet, merger_id=self.merger_id, epoch=self.epoch,
                           version=self.version, stamp=time.time(), summary=summary,
                           map_versions=e.map_versions(), history=history,
                           params=_scalars(e.params.to_dict()), alive=sorted(self.alive),
                           events=list(self.events) + (extra or []), stats=stats)

    def persist(self) -> None:
        """Save the state atomically (engine + epoch + version); keep it as the last good one."""
        from remmerg.codec.state import pack_state

        self.store.save(pack_state(self.engine), self.epoch, self.version,
                        {"history_by": self.history_by})

    # -- partitions: the state hand-over (remmerg.node.handover) -------------------
    def state_requests(self, now: float, period: float) -> list[str]:
        """Other mergers whose state to ask for now.

        A request is repeated until a hand-over of that merger arrives
        (:meth:`on_state`), after ``period``, ``2 * period``, ``4 * period`` ... s, at
        most ``STATE_RETRY_PERIODS * period`` apart: one request can go unanswered
        (sent when the other merger's token arrived but before its state
        queryable was declared or had reached us), and a stand-by publishes no
        tree that would ask again.
        """
        if not self.active:
            return []
        due = [m for m, at in self._want_state.items() if m in self.mergers and now >= at]
        for m in due:
            n = self._state_asks.get(m, 0)
            self._state_asks[m] = n + 1
            self._want_state[m] = now + period * min(2 ** n, STATE_RETRY_PERIODS)
            (log.info if n < 3 else log.debug)("asking merger %s for its state (request %d)",
                                                m, n + 1)
        return due

    def _got_state(self, merger_id: str) -> None:
        """A hand-over of ``merger_id`` arrived: no further request until a newer tree."""
        self._want_state.pop(merger_id, None)
        self._state_asks.pop(merger_id, None)

    def on_state(self, key: str, payload: bytes) -> bytes | None:
        """Another merger's state: merge it with ours and adopt the result.

        Returns the tree message to publish at once (it holds every map of both
        sides), or None (not active, nothing new, or malformed: counted, dropped).
        """
        from .handover import decode_handover, engine_state, merged_engine

        if not self.active:
            return None
        t0 = time.monotonic()
        try:
            snap, theirs = decode_handover(payload, self.fleet)
            if snap.merger_id == self.merger_id:
                return None
            if (snap.epoch, snap.version) <= self.absorbed.get(snap.merger_id, (-1, -1)):
                self._got_state(snap.merger_id)  # a repeated request answered: nothing new
                return None
            mine = engine_state(self.engine, self.merger_id, self.history_by)
            engine, history_by = merged_engine(mine, theirs,
                                               {r: m.grid for r, m in self.maps.items()},
                                               self.merger_id)
        except WireFormatError as exc:
            self._bad(key, exc)
            return None
        self._got_state(snap.merger_id)
        self.absorbed[snap.merger_id] = (snap.epoch, snap.version)
        self.engine, self.history_by = engine, history_by
        for robot, msg in self.maps.items():
            self.engine.update_map(robot, msg.grid, msg.version)
        self.epoch = max(self.epoch, snap.epoch) + 1
        self.version = max(self.version, snap.version, self.max_seen)
        self._published_body, self._dirty = None, True
        self.handovers += 1
        summary = self.engine.summary()
        self._advance(summary)
        self.persist()  # the merged state (and the version about to go out) first
        self.latest = self.tree_message(summary)
        self.heal_seconds = time.monotonic() - t0
        log.warning("merged the state of merger %s (epoch %d, version %d): %d maps, %d "
                    "hypotheses, %d rejected; now epoch %d, version %d", snap.merger_id,
                    snap.epoch, snap.version, len(self.engine.tree.maps),
                    len(self.engine.tree.hypotheses), len(self.engine.rejected),
                    self.epoch, self.version)
        return self.latest

    def held_mib(self) -> dict[str, float]:
        """MiB of map cells held: the engine's local maps and renders (``Engine.held_bytes``),
        plus the newer decoded maps and the payloads the node keeps beside them."""
        held = dict(self.engine.held_bytes()) if hasattr(self.engine, "held_bytes") else {}
        engine_grids = {id(g) for g in self.engine.grids.values()}
        held["newer_maps"] = sum(m.grid.logodds.nbytes for m in self.maps.values()
                                 if id(m.grid) not in engine_grids)
        held["payloads"] = sum(len(b) for b in self.raw_maps.values())
        return {k: round(v / 2**20, 2) for k, v in held.items()}

    def status(self) -> dict[str, Any]:
        """What the node reports in its status file."""
        e = self.engine
        return {"merger_id": self.merger_id, "fleet": self.fleet, "active": self.active,
                "epoch": self.epoch, "version": self.version, "iterations": self.iterations,
                "malformed": self.malformed, "overflow": self.overflow,
                "iteration_errors": self.iteration_errors, "alive": sorted(self.alive),
                "partial_trees": self.partial_trees, "stopped_early": self.stopped_early,
                "attempts": self.attempts,
                "mergers": sorted(self.mergers), "map_versions": e.map_versions(),
                "hypotheses": len(e.tree.hypotheses), "rejected": len(e.rejected),
                "history_total": e.history.total(), "missing_maps": e.missing_maps(),
                "deleted": sorted(x.hyp.id for x in e.rejected if x.kind == "deleted"),
                "dropped": list(self.dropped),
                "handovers": self.handovers, "absorbed": sorted(self.absorbed),
                "heal_seconds": round(self.heal_seconds, 4),
                "held_mib": self.held_mib(),
                **({"work": self.proposer.stats()} if hasattr(self.proposer, "stats") else {}),
                **({"memory": self.trimmer.stats()} if hasattr(self.trimmer, "stats") else {})}



def _accepts(fn: Callable[..., Any], name: str) -> bool:
    """Whether ``fn`` takes a keyword argument ``name`` (feature check of an engine hook)."""
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _event_dict(e: Any) -> dict[str, Any]:
    d = e.to_dict() if hasattr(e, "to_dict") else {"text": str(e)}
    return {k: v if v is None or isinstance(v, str | int | float | bool) else json.dumps(v)
            for k, v in d.items()}


def _scalars(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v if v is None or isinstance(v, str | int | float | bool) else str(v)
            for k, v in d.items()}
