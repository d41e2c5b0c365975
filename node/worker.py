"""``remmerg worker``: answers local-merge requests of the fleet's merger over Zenoh.

A worker runs on the server or on any machine of the fleet. It declares the
liveliness token ``remmerg/FLEET/alive/worker/ID`` (how the merger finds it) and a
queryable on ``remmerg/FLEET/work/ID/merge`` (:mod:`remmerg.codec.work`). Each
request names a local merger, its options, the pair's rejected transforms and two
maps by content hash, inlined the first time; the worker caches maps by hash
(``--cache-mb``), computes exactly ``get_merger(name).propose(a, b, rejected,
options)`` and replies with the candidates. A request for maps it no longer holds
gets a ``merge_missing`` reply, and the merger sends them again.

Zenoh's callback only queues the query; requests are computed one at a time on
the main thread (one core per worker: start one worker per spare core). A
malformed request is counted, logged and answered with an error reply; the
worker keeps running with its cache intact. SIGINT / SIGTERM stop it, closing
the session (a request in flight then gets no reply: the merger computes it).
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from remmerg.codec.keys import alive_key
from remmerg.codec.work import decode_request, encode_missing, encode_reply, work_key
from remmerg.errors import MapFormatError, WireFormatError

from .common import NodeUsageError, chunk_arg, run_cli, setup_logging, stop_on_signals
from .persist import atomic_write
from .session import ZenohOptions, add_zenoh_args, open_session, zenoh_config, zenoh_options

__all__ = ["MergeWorker", "WorkerConfig", "main", "run"]

log = logging.getLogger("remmerg.worker")


class MergeWorker:
    """The worker's logic, free of Zenoh: request bytes in, reply bytes out."""

    def __init__(self, cache_bytes: int = 256 << 20) -> None:
        self.cache: OrderedDict[str, Any] = OrderedDict()
        self.cache_bytes, self._held = cache_bytes, 0
        self.requests = self.computed = self.malformed = self.missing = self.hits = 0
        self.busy_seconds = 0.0
        self._mergers: dict[str, Any] = {}

    def _keep(self, digest: str, grid: Any) -> None:
        if digest in self.cache:
            self.cache.move_to_end(digest)
            return
        self.cache[digest] = grid
        self._held += grid.logodds.nbytes
        while self._held > self.cache_bytes and len(self.cache) > 2:
            self._held -= self.cache.popitem(last=False)[1].logodds.nbytes

    def _grid(self, digest: str, inline: Any) -> Any:
        if inline is not None:
            self._keep(digest, inline)
            return inline
        grid = self.cache.get(digest)
        if grid is not None:
            self.hits += 1
            self.cache.move_to_end(digest)
        return grid

    def handle(self, payload: bytes) -> bytes:
        """The reply to one request. Raises WireFormatError on a malformed one."""
        from remmerg.local_merging.local_merger import get_merger

        self.requests += 1
        try:
            req = decode_request(payload)
            merger = self._mergers.get(req.merger)
            if merger is None:
                merger = self._mergers[req.merger] = get_merger(req.merger)
        except (WireFormatError, ValueError) as exc:
            self.malformed += 1
            raise WireFormatError(str(exc)) from None
        a, b = self._grid(req.a_hash, req.a), self._grid(req.b_hash, req.b)
        lost = [h for h, g in ((req.a_hash, a), (req.b_hash, b)) if g is None]
        if lost:
            self.missing += 1
            return encode_missing(req.id, lost)
        t0 = time.perf_counter()
        try:
            result = merger.propose(a, b, req.rejected, req.options)
        except MapFormatError as exc:
            self.malformed += 1
            raise WireFormatError(f"maps refused by the merger: {exc}") from None
        dt = time.perf_counter() - t0
        self.busy_seconds += dt
        self.computed += 1
        return encode_reply(req.id, req.a_hash, req.b_hash, result, dt)

    def status(self) -> dict[str, Any]:
        return {"requests": self.requests, "computed": self.computed, "malformed": self.malformed,
                "missing": self.missing, "cache_hits": self.hits, "cached_maps": len(self.cache),
                "cached_bytes": self._held, "busy_seconds": round(self.busy_seconds, 3)}


@dataclass
class WorkerConfig:
    """Everything a worker needs (``main`` builds it from the command line)."""

    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    worker_id: str = "worker"
    cache_mb: float = 256.0
    threads: int = 1
    status: Path | None = None
    duration: float | None = None


def run(cfg: WorkerConfig, *, stop: threading.Event | None = None) -> int:
    """Serve requests until SIGINT/SIGTERM, ``stop`` or ``cfg.duration``."""
    import cv2

    cv2.setNumThreads(cfg.threads)  # one core per worker, as the merger's own merges
    stop = stop or stop_on_signals()
    worker = MergeWorker(int(cfg.cache_mb * (1 << 20)))
    inbox: queue.Queue[Any] = queue.Queue()
    fleet = cfg.zenoh.fleet
    with open_session(zenoh_config(cfg.zenoh)) as session:
        keep = [session.declare_queryable(work_key(fleet, cfg.worker_id), inbox.put),
                session.liveliness().declare_token(alive_key(fleet, "worker", cfg.worker_id))]
        log.info("worker %s serves %s", cfg.worker_id, work_key(fleet, cfg.worker_id))
        end = None if cfg.duration is None else time.monotonic() + cfg.duration
        last = 0.0
        while not stop.is_set() and (end is None or time.monotonic() < end):
            try:
                query = inbox.get(timeout=0.2)
            except queue.Empty:
                query = None
            if query is not None:
                _answer(query, worker)
            if cfg.status is not None and time.monotonic() - last > 1.0:
                atomic_write(cfg.status, json.dumps(worker.status()).encode())
                last = time.monotonic()
        del keep
    if cfg.status is not None:
        atomic_write(cfg.status, json.dumps(worker.status()).encode())
    log.info("worker %s stopped after %d requests", cfg.worker_id, worker.requests)
    return 0


def _answer(query: Any, worker: MergeWorker) -> None:
    try:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            query.reply(query.key_expr, worker.handle(payload))
        except WireFormatError as exc:
            if worker.malformed <= 10 or worker.malformed % 100 == 0:
                log.warning("malformed request #%d dropped: %s", worker.malformed, exc)
            query.reply_err(f"malformed request: {exc}"[:1000])
    finally:
        query.drop()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="remmerg worker", description=__doc__.split("\n\n")[0])
    p.add_argument("--id", dest="worker_id", default="worker",
                   help="this worker's id, unique in the fleet (default: worker)")
    p.add_argument("--cache-mb", type=float, default=256.0,
                   help="memory for maps cached by content hash (default 256)")
    p.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    p.add_argument("--status", type=Path, default=None, help="write a JSON status file here")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``remmerg worker``."""
    a = _parser().parse_args(argv)

    def go() -> int:
        if not a.cache_mb > 0 or a.threads < 1:
            raise NodeUsageError("--cache-mb must be > 0 and --threads >= 1")
        if a.duration is not None and not a.duration > 0:
            raise NodeUsageError(f"--duration must be positive, got {a.duration}")
        cfg = WorkerConfig(zenoh=zenoh_options(a), worker_id=chunk_arg(a.worker_id, "worker id"),
                           cache_mb=a.cache_mb, threads=a.threads, status=a.status,
                           duration=a.duration)
        setup_logging(a.log_level, f"worker[{cfg.worker_id}]")
        return run(cfg)

    return run_cli("remmerg worker", go)


if __name__ == "__main__":
    sys.exit(main())
