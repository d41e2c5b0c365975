"""``remmerg merger``: the fleet's merge service process (ReMMerg over Zenoh).

It subscribes to every robot's map (``remmerg/FLEET/map/*``), queries them at
start and whenever a robot's liveliness token appears, runs one engine
iteration at a time on a time budget (``--t-max``), and publishes the versioned
tree message on ``remmerg/FLEET/tree`` (also answered by a queryable) whenever
its content changed. It also stores the latest valid map of every robot and
answers map queries with them, so one query to the merger gives a late joiner
every local map, even of robots that are gone. After every iteration it persists its state atomically
(``--state``); restarted, it resumes from that file with ``epoch + 1`` and the
tree version still growing, and re-fetches the maps by query.

An iteration at 16-32 robots makes n - 1 merge attempts and may take seconds, so
the node does not wait for its end: it also publishes right after the
re-evaluation of changed maps (new map versions are then reflected) and right
after each accepted merge, reserving each such version in the state file first.
Inside an iteration it also keeps reading its mailbox: a new map version is
decoded, stored and served at once, and noted as pending; the engine takes it in
at the next iteration, which then starts without pause. The engine's
``should_stop`` hook (asked after re-evaluation and after each merge attempt)
ends the running iteration once a pending map has waited ``--map-wait`` seconds
(0.25 by default: at 32 robots that keeps the merge attempts per second of an
unbounded wait, with a quarter of its p95 latency); with an engine without the
hook (checked by signature) the map waits for the iteration's end.

One merger per fleet is designated, the others stand by (see
:mod:`remmerg.node.designation` for the rules: liveliness tokens, a start-up
window, an election of the smallest id, the larger id steps down). The node's
logic, free of Zenoh, is :class:`~remmerg.node.merge_service.MergeService`; this
module is the process around it: config, Zenoh declarations, the main loop, the
command line.

Callbacks only hand bytes to a :class:`~remmerg.node.session.Mailbox`; all
decoding and merging happens on the main thread. Malformed messages are
counted, logged with the sender's key and dropped. SIGINT / SIGTERM stop it
after the current iteration, closing the session.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from remmerg.tools.common import D_MAX_HELP

from remmerg.codec.keys import alive_key, map_key, state_key, tree_key

from .common import NodeUsageError, chunk_arg, run_cli, setup_logging, stop_on_signals
from .designation import discover, settle
from .memory import Trimmer
from .merge_service import MergeService
from .persist import atomic_write, load_merger_state
from .session import (
    Mailbox,
    ZenohOptions,
    add_zenoh_args,
    open_session,
    publisher,
    zenoh_config,
    zenoh_options,
)

__all__ = ["MergeServiceConfig", "MergeService", "run", "main"]

log = logging.getLogger("remmerg.merger")


@dataclass
class MergeServiceConfig:
    """Everything a merger node needs (``main`` builds it from the command line)."""

    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(hub=True))
    merger_id: str = "merger"
    state: Path | None = None
    t_max: float = 1.0
    params: dict[str, Any] = field(default_factory=dict)
    standby: bool = False
    discover: float = 1.0
    idle: float = 5.0
    status: Path | None = None
    duration: float | None = None
    partial_trees: bool = True
    map_wait: float = 0.25
    #: farm local merges out to ``remmerg worker`` processes when any is alive
    workers: bool = True
    work_timeout: float = 5.0
    #: ``malloc_trim`` after this many seconds without an iteration (0: never; node/memory.py)
    malloc_trim: float = 2.0


def _declare(session: Any, node: MergeService, box: Mailbox, cfg: MergeServiceConfig) -> list[Any]:
    """Token, subscribers and queryables of the merger; the caller keeps them referenced
    (a dropped token is withdrawn at once)."""
    fleet, tkey = node.fleet, tree_key(node.fleet)

    def on_query(query: Any) -> None:
        if node.latest is not None and node.active:
            query.reply(tkey, node.latest)

    def on_map_query(query: Any) -> None:
        # The merger is the fleet's map storage too: one query to it gives a late
        # joiner every map, including those of robots that are gone.
        for robot, payload in node.raw_maps.items():
            k = map_key(fleet, robot)
            if query.key_expr.intersects(k):
                query.reply(k, payload)

    def on_state_query(query: Any) -> None:
        # the hand-over of a partition's heal: our last persisted state, active or not
        snap = node.store.snapshot
        if snap is not None:
            query.reply(state_key(fleet, node.merger_id), snap)

    # Subscribers and queryables first, the token last: another merger that sees the
    # token asks for our state at once, so the state queryable is declared before
    # (one that finds none asks again: MergeService.state_requests).
    keep: list[Any] = [
        session.declare_subscriber(map_key(fleet), box.on_sample),
        session.declare_subscriber(tkey, box.on_sample),
        session.liveliness().declare_subscriber(alive_key(fleet), box.on_liveliness, history=True),
        session.declare_queryable(tkey, on_query),
        session.declare_queryable(map_key(fleet), on_map_query),
        session.declare_queryable(state_key(fleet, node.merger_id), on_state_query),
        session.liveliness().declare_token(alive_key(fleet, "merger", node.merger_id))]
    discover(session, fleet, cfg.discover, on_token=node.on_liveliness, on_tree=node.on_tree)
    return keep


def run(cfg: MergeServiceConfig, *, stop: threading.Event | None = None) -> int:
    """Run a merger node until SIGINT/SIGTERM, ``stop`` or ``cfg.duration``."""
    if cfg.state is not None:
        load_merger_state(cfg.state)  # a corrupt state file fails here, with one line
    stop = stop or stop_on_signals()
    node = MergeService(cfg.zenoh.fleet, cfg.merger_id, params=cfg.params, state=cfg.state,
                      t_max=cfg.t_max, idle=cfg.idle, map_wait=cfg.map_wait)
    box = Mailbox()
    with open_session(zenoh_config(cfg.zenoh, hub=True)) as session:
        keep = _declare(session, node, box, cfg)
        settle(box.wait, lambda: _drain(session, node, box), cfg.discover)
        pub = publisher(session, tree_key(node.fleet))
        if cfg.partial_trees:
            node.publish = pub.put
        node.poll = lambda: _drain(session, node, box)
        node.trimmer = Trimmer(cfg.malloc_trim)
        if cfg.workers:
            from .work_client import RemoteProposer

            node.proposer = RemoteProposer(session, node.fleet, timeout=cfg.work_timeout)
        if node.designation.stands_by_at_start(cfg.standby):
            log.info("merger %s stands by (other mergers alive: %s)", node.merger_id,
                     ", ".join(sorted(node.mergers)) or "none, --standby given")
        else:
            node.activate()
        session.get(map_key(node.fleet), handler=box.on_reply, timeout=cfg.discover * 5)
        _loop(session, node, box, pub, cfg, stop)
        if node.proposer is not None:
            node.proposer.close()
        del keep
    _write_status(cfg.status, node)
    log.info("merger %s stopped at version %d", node.merger_id, node.version)
    return 0


def _drain(session: Any, node: MergeService, box: Mailbox, pub: Any = None) -> None:
    """Hand the mailbox's liveliness events, trees and maps to the node."""
    samples, events = box.take()
    node.overflow = box.overflow
    for key, what in events:
        robot = node.on_liveliness(key, what)
        if robot is not None:
            session.get(map_key(node.fleet, robot), handler=box.on_reply, timeout=5.0)
    for key, payload in samples:
        if key.endswith("/tree"):
            node.on_tree(key, payload)
        elif "/state/" in key:
            node.stashed_states.append((key, payload))  # merged between iterations
        else:
            node.on_map(key, payload)
    if pub is None:
        return
    stashed, node.stashed_states = node.stashed_states, []
    for key, payload in stashed:
        tree = node.on_state(key, payload)
        if tree is not None:  # a heal: publish the merged tree, fetch the maps we lack
            pub.put(tree)
            session.get(map_key(node.fleet), handler=box.on_reply, timeout=5.0)


def _loop(session: Any, node: MergeService, box: Mailbox, pub: Any, cfg: MergeServiceConfig,
          stop: threading.Event) -> None:
    start = time.monotonic()
    last_status, partial = -1.0, 0
    while not stop.is_set():
        now = time.monotonic()
        if cfg.duration is not None and now - start >= cfg.duration:
            break
        # new map versions taken in after an iteration: start the next one at once
        box.wait(0.0 if node.fresh_maps else 0.02 if node._dirty and node.active else 0.5)
        _drain(session, node, box, pub)
        if node.designation.probe_due(now, cfg.discover):
            session.get(tree_key(node.fleet), handler=box.on_reply, timeout=cfg.discover)
        for other in node.state_requests(now, cfg.discover):
            session.get(state_key(node.fleet, other), handler=box.on_reply, timeout=5.0)
        if node.should_activate(now, standby=cfg.standby, quiet=3 * cfg.discover):
            node.activate()
        iterations = node.iterations
        tree = node.step(time.monotonic())
        if node.iterations != iterations:
            node.trimmer.busy()
        else:
            node.trimmer.maybe()  # idle: the last iteration's freed pages back to the system
        if tree is not None:
            pub.put(tree)
            log.debug("published tree version %d (%d bytes)", node.version, len(tree))
        now = time.monotonic()
        fresh = tree is not None or node.partial_trees != partial  # status follows every tree
        if cfg.status is not None and (fresh or now - last_status > 1.0):
            _write_status(cfg.status, node)
            last_status, partial = now, node.partial_trees


def _write_status(path: Path | None, node: MergeService) -> None:
    if path is not None:
        atomic_write(path, json.dumps(node.status()).encode())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="remmerg merger", description=__doc__.split("\n\n")[0])
    p.add_argument("--id", dest="merger_id", default="merger", help="this merger's id (default: merger)")
    p.add_argument("--state", type=Path, default=None,
                   help="state file, written atomically after every iteration and resumed from")
    p.add_argument("--t-max", type=float, default=1.0, help="time budget of one iteration (s)")
    p.add_argument("--hset", type=int, default=16)
    p.add_argument("--dmax", type=int, default=2, help=D_MAX_HELP + " (default 2)")
    p.add_argument("--threshold", type=float, default=0.95)
    p.add_argument("--adaptive", action=argparse.BooleanOptionalAction, default=True,
                   help="adaptive threshold, thesis table 5.6 (default: on; --no-adaptive: fixed)")
    p.add_argument("--merger", default="hough", help="local merger: hough, features, correlation, auto")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="any other engine parameter (EngineParams field), e.g. ambiguity=0.02")
    p.add_argument("--standby", action="store_true",
                   help="start as a stand-by: take over only when the designated merger goes")
    p.add_argument("--discover", type=float, default=1.0,
                   help="seconds to look for other mergers and the latest tree at start")
    p.add_argument("--idle", type=float, default=5.0,
                   help="iterate at least this often (s) even without new data")
    p.add_argument("--map-wait", type=float, default=os.environ.get("REMMERG_MAP_WAIT", "0.25"),
                   help="end a running iteration early once a new map version waited this long (s); "
                        "needs an engine with the should_stop hook (default 0.25; env REMMERG_MAP_WAIT)")
    p.add_argument("--status", type=Path, default=None, help="write a JSON status file here")
    p.add_argument("--partial-trees", choices=("on", "off"),
                   default=os.environ.get("REMMERG_PARTIAL_TREES", "on"),
                   help="also publish within an iteration, after re-evaluation and each accept "
                        "(default on; env REMMERG_PARTIAL_TREES, for benchmarks)")
    p.add_argument("--workers", choices=("on", "off"), default="on",
                   help="send local merges to `remmerg worker` processes when any is alive "
                        "(default on; with none alive the merger works alone)")
    p.add_argument("--work-timeout", type=float, default=5.0,
                   help="seconds a worker may take for a request beyond its queue share "
                        "before the merger computes it itself (default 5)")
    p.add_argument("--malloc-trim", type=float, default=os.environ.get("REMMERG_MALLOC_TRIM", "2"),
                   metavar="S",
                   help="return freed heap pages to the system (glibc malloc_trim) once no "
                        "iteration ran for S seconds, once per pause; 0: never (default 2; "
                        "env REMMERG_MALLOC_TRIM)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def _engine_params(pairs: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` flags -> EngineParams fields (values parsed as JSON, else strings)."""
    from dataclasses import fields

    from remmerg.global_merging.engine import EngineParams

    names = {f.name for f in fields(EngineParams)}
    out: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or name not in names:
            raise NodeUsageError(f"--param {pair!r}: expected NAME=VALUE with NAME one of "
                                 f"{', '.join(sorted(names))}")
        try:
            out[name] = json.loads(text)
        except json.JSONDecodeError:
            out[name] = text
    return out


def config_from_args(a: argparse.Namespace) -> MergeServiceConfig:
    """The node config of parsed flags."""
    params: dict[str, Any] = {"hset": a.hset, "d_max": a.dmax, "threshold": a.threshold,
                              "adaptive": a.adaptive, "merger": a.merger, "t_max": a.t_max}
    params.update(_engine_params(a.param))
    from remmerg.global_merging.engine import EngineParams

    try:
        EngineParams.from_dict(params)
    except (TypeError, ValueError) as exc:
        raise NodeUsageError(f"engine parameters: {exc}") from None
    if a.duration is not None and not a.duration > 0:
        raise NodeUsageError(f"--duration must be a positive number of seconds, got {a.duration}")
    if not a.work_timeout > 0:
        raise NodeUsageError(f"--work-timeout must be a positive number of seconds, got {a.work_timeout}")
    if not a.map_wait >= 0:
        raise NodeUsageError(f"--map-wait must be a number of seconds >= 0, got {a.map_wait}")
    if not a.malloc_trim >= 0:
        raise NodeUsageError(f"--malloc-trim must be a number of seconds >= 0, got {a.malloc_trim}")
    return MergeServiceConfig(zenoh=zenoh_options(a, hub=True), merger_id=chunk_arg(a.merger_id, "merger id"),
                        state=a.state, t_max=a.t_max, params=params, standby=a.standby,
                        discover=a.discover, idle=a.idle, status=a.status, duration=a.duration,
                        partial_trees=a.partial_trees == "on", map_wait=a.map_wait,
                        workers=a.workers == "on", work_timeout=a.work_timeout,
                        malloc_trim=a.malloc_trim)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``remmerg merger``."""
    a = _parser().parse_args(argv)

    def go() -> int:
        cfg = config_from_args(a)
        setup_logging(a.log_level, f"merger[{cfg.merger_id}]")
        return run(cfg)

    return run_cli("remmerg merger", go)


if __name__ == "__main__":
    sys.exit(main())
