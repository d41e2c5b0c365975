"""The merger's side of remote local merges: a proposer that farms attempts out.

:class:`RemoteProposer` plugs into the engine (``engine.proposer``,
:mod:`remmerg.global_merging.proposer`). It follows the workers' liveliness
tokens (``remmerg/FLEET/alive/worker/*``). When the engine plans an iteration's
attempts it keeps the first (the engine computes it at once) and sends the next
ones to the workers, each kept ``depth`` (2) requests ahead (``session.get`` on the
worker's key, :mod:`remmerg.codec.work`), topping them up at every attempt; the
merger computes whatever no worker took, so the workers compute while the merger
computes and judges. Maps go inline the first time a worker is sent them, then
by content hash only.

When the engine asks for an attempt, the proposer looks for a request with the
very same inputs (:meth:`ProposalRequest.key`) and waits for its reply until its
deadline. A reply is used only if it decodes, is for this request (id and both
hashes), holds at most ``hset`` candidates best first, and every candidate's
EvaLIM, re-computed here, equals what the worker reported; then the result is
exactly what ``merger.propose`` would have returned here. Anything else -- no
worker, a worker gone mid-request (its query ends without a reply), a late reply,
an error reply, garbage, a reply of another request, a wrong score -- is counted
and the merge is computed here. A ``merge_missing`` reply (the worker lost its
cache) is retried once with the maps inlined.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from remmerg.codec.keys import alive_key
from remmerg.codec.work import decode_reply, encode_request, work_key
from remmerg.errors import WireFormatError
from remmerg.global_merging.proposer import ProposalRequest, Proposer
from remmerg.local_merging.local_merger import LocalMerger, MergeOptions, MergeResult
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D

__all__ = ["RemoteProposer"]

log = logging.getLogger("remmerg.merger")

#: A worker's score must equal ours to this tolerance (both run the same code on
#: the same cells, so honest replies agree exactly).
SCORE_TOL = 1e-9
#: Requests (answered or not) kept for the engine at most: each holds its two maps,
#: so this bounds the memory they pin; one not asked for 10 s past its deadline goes.
MAX_KEPT = 64
#: Maps remembered as held by each worker (its LRU may have dropped some: it says so).
SENT_MEMORY = 256


@dataclass
class _Pending:
    """One request in flight (or answered, waiting for the engine)."""

    req: ProposalRequest
    rid: str
    worker: str
    deadline: float
    done: threading.Event = field(default_factory=threading.Event)
    replies: list[bytes] = field(default_factory=list)
    errors: int = 0
    retried: bool = False


class RemoteProposer(Proposer):
    """Farms the engine's planned attempts out to ``remmerg worker`` processes.

    Parameters
    ----------
    session
        An open Zenoh session.
    fleet
        The fleet's key chunk.
    timeout
        Seconds a request may take beyond its queue position's share
        (``deadline = sent + timeout + position * mean worker seconds``).
    overtake
        Compute a merge here rather than wait longer for a worker than a merge
        takes here (the default); off, the merger waits until the deadline.
    depth
        Requests queued at one worker at a time. Deeper queues keep a worker busy
        through the merger's judging, but a request whose pair an accept (or a new
        map version) changed meanwhile is computed for nothing.
    """

    def __init__(self, session: Any, fleet: str, *, timeout: float = 5.0,
                 depth: int = 2, overtake: bool = True) -> None:
        self.session, self.fleet = session, fleet
        self.timeout, self.depth, self.overtake = timeout, depth, overtake
        self._plan: list[tuple[tuple[Any, ...], ProposalRequest]] = []
        self._lock = threading.Lock()
        self.workers: set[str] = set()
        self._pending: OrderedDict[tuple[Any, ...], _Pending] = OrderedDict()
        self._held: dict[str, OrderedDict[str, None]] = {}
        self._ids = itertools.count(1)
        self._prefix = f"{time.time_ns():x}"
        self.mean_seconds = 0.2  # running mean of a worker's compute time
        #: running mean of a merge computed here; None until one was
        self.local_seconds: float | None = None
        self.counts = dict(sent=0, used=0, local=0, fallback=0, malformed=0, wrong=0,
                           foreign=0, lost=0, late=0, overtaken=0, missing=0, bytes_sent=0,
                           bytes_received=0)
        self._token_prefix = alive_key(fleet, "worker")[:-1]
        self._sub = session.liveliness().declare_subscriber(
            alive_key(fleet, "worker"), self._on_token, history=True)

    # -- workers ------------------------------------------------------------
    def _on_token(self, sample: Any) -> None:
        wid = str(sample.key_expr)[len(self._token_prefix):]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.workers.add(wid)
            else:
                self.workers.discard(wid)
                self._held.pop(wid, None)
        log.info("worker %s %s", wid, "joined" if sample.kind == zenoh.SampleKind.PUT else "left")

    def capacity(self) -> int:
        with self._lock:
            return len(self.workers)

    def close(self) -> None:
        self._sub.undeclare()

    # -- sending ------------------------------------------------------------
    def prefetch(self, requests: Sequence[ProposalRequest]) -> None:
        # The first planned attempt is the engine's next: it computes that one now.
        # The rest wait in the plan; each worker is kept ``depth`` requests ahead.
        self._expire(time.monotonic())
        self._plan = [(r.key(), r) for r in requests[1:]]
        self._top_up()

    def _top_up(self) -> None:
        """Send the plan's next requests to the workers with room in their queue."""
        with self._lock:
            workers = sorted(self.workers)
        if not workers or not self._plan:
            return
        queued = dict.fromkeys(workers, 0)
        for p in self._pending.values():
            if p.worker in queued and not p.done.is_set():
                queued[p.worker] += 1
        now = time.monotonic()
        while self._plan:
            room = [w for w in workers if queued[w] < self.depth]
            if not room:
                return
            key, req = self._plan.pop(0)
            if key in self._pending:
                continue
            wid = min(room, key=lambda w: (queued[w], w))
            queued[wid] += 1
            p = _Pending(req, f"{self._prefix}-{next(self._ids)}", wid,
                         now + self.timeout + queued[wid] * self.mean_seconds)
            self._pending[key] = p
            self._send(p, inline=False)

    def _send(self, p: _Pending, *, inline: bool) -> None:
        held = self._held.setdefault(p.worker, OrderedDict())
        ia, ib = inline or p.req.a_hash not in held, inline or p.req.b_hash not in held
        payload = encode_request(p.req, p.rid, inline_a=ia, inline_b=ib)
        for h in (p.req.a_hash, p.req.b_hash):
            held[h] = None
            held.move_to_end(h)
        while len(held) > SENT_MEMORY:
            held.popitem(last=False)
        p.done.clear()
        self.counts["sent"] += 1
        self.counts["bytes_sent"] += len(payload)

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                p.replies.append(data := reply.ok.payload.to_bytes())
                self.counts["bytes_received"] += len(data)
            else:
                p.errors += 1

        try:
            self.session.get(work_key(self.fleet, p.worker),
                             zenoh.handlers.Callback(on_reply, p.done.set), payload=payload,
                             target=zenoh.QueryTarget.BEST_MATCHING,
                             consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=max(0.1, p.deadline - time.monotonic()))
        except zenoh.ZError as exc:
            log.warning("request to worker %s not sent: %s", p.worker, exc)
            p.done.set()

    def _expire(self, now: float) -> None:
        """Forget requests past their deadline the engine never asked for, and cap
        the answered ones kept for a later iteration."""
        for key in [k for k, p in self._pending.items() if p.deadline < now - 10.0]:
            del self._pending[key]
        while len(self._pending) > MAX_KEPT:
            self._pending.popitem(last=False)

    # -- answering the engine -------------------------------------------------
    def propose(self, merger: LocalMerger, a: OccupancyGrid, b: OccupancyGrid,
                rejected: Sequence[Rigid2D], options: MergeOptions) -> MergeResult:
        if self._pending or self._plan:
            req = ProposalRequest.make(merger.name, a, b, rejected, options)
            key = req.key()
            p = self._pending.pop(key, None)
            # whatever the engine reaches is no longer sent; the workers get the next
            self._plan = [(k, r) for k, r in self._plan if k != key]
            self._top_up()
            if p is not None:
                res = self._collect(p, req)
                if res is not None:
                    self.counts["used"] += 1
                    return res
                self.counts["fallback"] += 1
        self.counts["local"] += 1
        t0 = time.perf_counter()
        res = merger.propose(a, b, rejected, options)
        dt = time.perf_counter() - t0
        self.local_seconds = dt if self.local_seconds is None else 0.8 * self.local_seconds + 0.2 * dt
        return res

    def _collect(self, p: _Pending, req: ProposalRequest) -> MergeResult | None:
        """The verified result of ``p``; None if none. It waits until the deadline, but
        no longer than a merge takes here: a worker that is that far behind (its
        core is busy with other work) is overtaken, so a worker never slows the
        merger by more than one local merge's time."""
        while True:
            now = time.monotonic()
            until = p.deadline if self.local_seconds is None or not self.overtake else \
                min(p.deadline, now + self.local_seconds)
            if not p.done.wait(max(0.0, until - now)) and not p.replies:
                self.counts["late" if until >= p.deadline else "overtaken"] += 1
                return None
            if not p.replies:
                self.counts["lost"] += 1  # error reply, or the worker went away
                return None
            try:
                reply = decode_reply(p.replies[0])
            except WireFormatError as exc:
                self._count("malformed", p, exc)
                return None
            if reply.id != p.rid or (reply.result is not None and
                                     (reply.a_hash, reply.b_hash) != (req.a_hash, req.b_hash)):
                self._count("foreign", p, "a reply for another request")
                return None
            if reply.missing and not p.retried and p.worker in self.workers:
                self.counts["missing"] += 1
                p.retried, p.replies = True, []
                self._held.pop(p.worker, None)
                p.deadline = time.monotonic() + self.timeout + self.mean_seconds
                self._send(p, inline=True)
                continue
            if reply.result is None:
                return None
            why = _check(reply.result, req)
            if why:
                self._count("wrong", p, why)
                return None
            self.mean_seconds = 0.8 * self.mean_seconds + 0.2 * reply.seconds
            return reply.result

    def _count(self, what: str, p: _Pending, why: Any) -> None:
        self.counts[what] += 1
        if self.counts[what] <= 10 or self.counts[what] % 100 == 0:
            log.warning("reply of worker %s dropped (%s #%d): %s", p.worker, what,
                        self.counts[what], why)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            workers = sorted(self.workers)
        return {"workers": workers, **self.counts}


def _check(res: MergeResult, req: ProposalRequest) -> str:
    """Why a worker's result is not what ``merger.propose`` gives here ("" if it is)."""
    opts = req.options
    if res.merger != req.merger:
        return f"merger {res.merger!r}, asked {req.merger!r}"
    if len(res.candidates) > opts.hset or len(res.skipped) > opts.hset:
        return f"more than hset = {opts.hset} candidates"
    scores = [c.score for c in res.candidates]
    if any(x < y for x, y in zip(scores, scores[1:], strict=False)):
        return "candidates not best first"
    ev = opts.evaluator(req.a, req.b)
    for c in (*res.candidates, *res.skipped):
        r = ev.evaluate(c.transform)
        if not (math.isclose(r.score, c.score, abs_tol=SCORE_TOL)
                and math.isclose(r.s_occ, c.s_occ, abs_tol=SCORE_TOL)
                and math.isclose(r.s_free, c.s_free, abs_tol=SCORE_TOL)
                and r.overlap_cells == c.overlap_cells):
            return f"EvaLIM here {r.score:.6f}, worker says {c.score:.6f}"
    return ""
