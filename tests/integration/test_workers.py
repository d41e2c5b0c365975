"""Local merges farmed out to ``remmerg worker`` processes over Zenoh on loopback.

The merger's engine runs in this process with the node's RemoteProposer (the code
``remmerg merger`` runs); workers are real processes. Every run is compared with
the same engine alone on the same staged fleet: decisions must not depend on the
workers, which one answered, or whether one died or lied.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from remmerg.node.session import ZenohOptions, open_session
from remmerg.node.work_client import RemoteProposer

from remmerg.codec.keys import alive_key
from remmerg.codec.work import decode_request, encode_reply, work_key
from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.local_merging.local_merger import get_merger
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import read_map

from .conftest import Fleet, Proc, free_port, read_json, remmerg, wait_for, write_fleet_maps

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

FLEET = "wtest"


def _stages(tmp: Path) -> list[dict[str, OccupancyGrid]]:
    """Six overlapping crops; stage 0 shows each one's first 60 % of rows, stage 1 all."""
    grids = {p.stem: read_map(p) for p in write_fleet_maps(tmp / "maps", n=6)}
    first = {}
    for name, g in grids.items():
        lo = g.logodds.copy()
        lo[int(0.6 * lo.shape[0]):] = 0.0
        first[name] = OccupancyGrid(lo, g.resolution, g.origin)
    return [first, grids]


def _run(stages: list[dict[str, OccupancyGrid]], proposer: Any = None,
         between: Any = None) -> tuple[dict[str, Any], list[tuple[Any, ...]]]:
    eng = Engine(EngineParams())
    if proposer is not None:
        eng.proposer = proposer
    events = []
    for k, stage in enumerate(stages):
        if between is not None:
            between(k)
        for name, g in stage.items():
            eng.update_map(name, g, k + 1)
        for _ in range(3):
            events += [(e.kind, e.left, e.right, e.hypothesis, e.score, e.reason)
                       for e in eng.iterate(None)]
    s = eng.summary()
    return {k: s[k] for k in ("hypotheses", "roots", "rejected", "maps")}, events


@pytest.fixture(scope="module")
def staged(tmp_path_factory: pytest.TempPathFactory) -> tuple[list, tuple]:
    stages = _stages(tmp_path_factory.mktemp("staged"))
    return stages, _run(stages)


@pytest.fixture
def hub(tmp_path: Path) -> Iterator[tuple[Any, str, Path]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opts = ZenohOptions(listen=[endpoint], connect=[], fleet=FLEET)
    (tmp_path / "logs").mkdir()
    with open_session(opts) as s:
        yield s, endpoint, tmp_path


def _worker(hub: tuple[Any, str, Path], wid: str) -> Proc:
    _, endpoint, tmp = hub
    return Proc(wid, remmerg("worker", "--id", wid, "--fleet", FLEET, "--no-multicast",
                             "--listen", "tcp/127.0.0.1:0", "--connect", endpoint,
                             "--status", str(tmp / f"{wid}.json")), tmp / "logs").start()


def test_two_workers_build_the_tree_of_the_merger_alone(staged, hub):
    stages, reference = staged
    workers = [_worker(hub, "wa"), _worker(hub, "wb")]
    # overtake off: on a loaded machine the merger would rather compute than wait,
    # and this test is about the replies being used
    prop = RemoteProposer(hub[0], FLEET, timeout=20.0, overtake=False)
    try:
        wait_for(lambda: prop.capacity() == 2, 30, "both workers' tokens")
        assert _run(stages, prop) == reference
        assert reference[0]["hypotheses"], "the staged fleet merges something"
        assert prop.counts["used"] > 0 and prop.counts["wrong"] == 0, prop.counts
        assert prop.counts["malformed"] == prop.counts["foreign"] == 0
    finally:
        prop.close()
        for w in workers:
            w.stop()


class _Killer(RemoteProposer):
    """Kills a worker (SIGKILL) at the engine's second attempt, requests in flight."""

    victim: Proc | None = None

    def propose(self, *args: Any, **kw: Any) -> Any:
        if self.victim is not None and self.counts["used"] + self.counts["local"] >= 1:
            self.victim.stop(signal.SIGKILL)
            self.victim = None
        return super().propose(*args, **kw)


def test_a_worker_killed_mid_iteration_changes_nothing_but_time(staged, hub):
    stages, reference = staged
    workers = [_worker(hub, "wa"), _worker(hub, "wb")]
    prop = _Killer(hub[0], FLEET, timeout=3.0)
    try:
        wait_for(lambda: prop.capacity() == 2, 30, "both workers' tokens")
        prop.victim = workers[0]
        assert _run(stages, prop) == reference
        assert not workers[0].alive()
        wait_for(lambda: prop.capacity() == 1, 30, "the killed worker's token to go")
        assert prop.counts["used"] > 0
    finally:
        prop.close()
        for w in workers:
            w.stop()


def test_garbage_and_foreign_replies_are_dropped_and_counted(staged, hub):
    stages, reference = staged
    session, endpoint, _ = hub
    mode = {"now": ""}
    opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[endpoint], fleet=FLEET)
    merger = get_merger("hough")

    def lie(res: Any) -> Any:
        c = res.candidates[0]
        worse = type(c)(c.transform, max(0.0, c.score - 0.2), c.s_occ, c.s_free,
                        c.overlap_cells, c.merger)
        return replace(res, candidates=(worse, *res.candidates[1:]))

    def on_query(query: Any) -> None:
        try:
            if mode["now"] == "garbage":
                query.reply(query.key_expr, b"\x93garbage")
            elif mode["now"] == "empty":
                query.reply(query.key_expr, msgpack.packb({"schema": 1, "kind": "merge_reply"}))
            else:
                req = decode_request(query.payload.to_bytes())
                res = merger.propose(req.a, req.b, req.rejected, req.options)
                rid = "someone-else" if mode["now"] == "foreign" else req.id
                if mode["now"] == "lie" and res.candidates:
                    res = lie(res)
                query.reply(query.key_expr, encode_reply(rid, req.a_hash, req.b_hash, res, 0))
        finally:
            query.drop()

    with open_session(opts) as evil:
        keep = [evil.declare_queryable(work_key(FLEET, "evil"), on_query),
                evil.liveliness().declare_token(alive_key(FLEET, "worker", "evil"))]
        for now, counter in (("garbage", "malformed"), ("empty", "malformed"),
                             ("foreign", "foreign"), ("lie", "wrong")):
            mode["now"] = now
            # The merger waits for every reply (no overtaking by a local merge, a
            # generous deadline): under load a reply must still arrive, to be counted.
            prop = RemoteProposer(session, FLEET, timeout=20.0, overtake=False)
            try:
                wait_for(lambda p=prop: p.capacity() == 1, 30, "the hostile worker's token")
                assert _run(stages, prop) == reference, now
                assert prop.counts[counter] > 0 and prop.counts["used"] == 0, (now, prop.counts)
            finally:
                prop.close()
        del keep


def test_workers_joining_and_leaving_are_used_then_not_waited_for(staged, hub, tmp_path):
    stages, reference = staged
    prop = RemoteProposer(hub[0], FLEET, timeout=30.0, overtake=False)
    procs: list[Proc] = []
    seen: dict[str, int] = {}

    def between(k: int) -> None:
        if k == 1:  # a worker joins before the second stage ...
            procs.append(_worker(hub, "wj"))
            wait_for(lambda: prop.capacity() == 1, 30, "the joining worker")
        seen[f"used{k}"] = prop.counts["used"]

    turned = {k: OccupancyGrid(np.rot90(g.logodds, 2).copy(), g.resolution, g.origin)
              for k, g in stages[1].items()}  # every map changes: merges undone, redone
    stages3 = [stages[0], turned, stages[1]]
    reference3 = _run(stages3)
    try:
        def leave(k: int) -> None:
            between(k)
            if k == 2:  # ... and leaves before the third
                procs[0].stop()
                wait_for(lambda: prop.capacity() == 0, 30, "the leaving worker's token to go")
        assert _run(stages3, prop, leave) == reference3
        assert seen["used1"] == 0 and seen["used2"] > 0  # used once it joined
        assert prop.counts["late"] == 0  # never waited for a worker that had gone
    finally:
        prop.close()
        for p in procs:
            p.stop()


def test_merger_process_uses_workers(tmp_path: Path):
    """`remmerg merger` with two `remmerg worker`s merges five maps and sends them work."""
    maps = write_fleet_maps(tmp_path / "maps", n=5)  # r0 and r4 do not overlap: fails too
    f = Fleet(tmp_path, FLEET + "p", maps)
    try:
        for wid in ("w1", "w2"):
            f.start(wid, remmerg("worker", "--id", wid, "--status", str(tmp_path / f"{wid}.json"),
                                 *f.zargs()))
        for i in range(5):
            f.robot(i)
        wait_for(lambda: all("up on" in f.procs[f"r{i}"].text() for i in range(5)), 30,
                 "the five robots")
        # Started last, and looking 2 s for another merger before it takes over, the
        # merger has every map and both workers' tokens before its first iteration, so
        # that iteration plans four attempts and sends three. (Started first, it saw each
        # map arrive alone, and on a fast machine merged them all before seeing a worker.)
        f.merger("merger", "--discover", "2")
        st = wait_for(lambda: (s := f.status("merger")) and s.get("hypotheses") == 4 and s,
                      60, "the merger's tree of five maps")
        assert set(st["work"]["workers"]) <= {"w1", "w2"} and st["work"]["sent"] > 0
        # This fleet merges with every attempt accepted, so the replies are mostly for
        # plans an accept changed: the merger asked, the workers computed.
        wait_for(lambda: sum((read_json(tmp_path / f"{w}.json") or {}).get("computed", 0)
                             for w in ("w1", "w2")) > 0, 30, "merges computed by the workers")
        assert st["work"].get("malformed", 0) == st["work"].get("wrong", 0) == 0
    except AssertionError:
        print(f.logs())
        raise
    finally:
        f.stop_all()
