"""Benchmark of the merger's memory, in one process and deterministically.

``tools/bench memory [--fleet DIR] [--robots 64] [--plan 320:12,340:2,...] [--trace 8]
[--malloc-trim]`` drives the merge service's logic (:class:`~remmerg.node.merge_service.MergeService`,
what ``remmerg merger`` runs, without Zenoh) with a recorded fleet's stages: for each
item of the plan every robot's stage K is encoded as its robot node would
(``encode_map``, only when its cells changed), handed to the service, and one
iteration runs. Nothing depends on the clock or on other processes, so two runs of
one plan do the same work, and a ten-minute fleet costs its iterations' CPU only.

A plan item is ``K:R`` (stage K, the K-th ``stage_*.yaml`` of each robot in name
order, R iterations) or ``A/B:R`` (stages A and B in
turn, R iterations: maps that change every iteration but keep their size). Every
``--every`` iterations it prints the process's RSS, glibc's heap in use and free
(``mallinfo2``: free-but-resident memory is fragmentation), the cells the service
holds (``MergeService.held_mib``: local maps and the renders of the hypotheses),
the tree, and with ``--trace N`` the memory traced by ``tracemalloc`` (N frames); at
the end, with ``--trace``, the allocation sites that grew most between the first
and the last sample. ``--malloc-trim`` calls ``malloc_trim`` after every iteration,
as the merger process does (``--malloc-trim 1``).

The default fleet is the 64-robot recording of ``tools/bench service
--robots-from replay`` in ``/tmp/remmerg-bench-fleets/replay/``.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import hashlib
import json
import os
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_PLAN", "main", "parse_plan"]

#: the maps of the second half of a 10-minute run (tools/bench service --duration 600)
DEFAULT_PLAN = ",".join(["320:12"] + [f"{k}:2" for k in range(340, 621, 20)])


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                 "uordblks", "fordblks", "keepcost")]


def _mallinfo() -> dict[str, float]:
    """glibc's heap figures in MiB (empty without ``mallinfo2``)."""
    try:
        fn = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return {}
    fn.restype = _MallInfo2
    mi = fn()
    return {"heap_used": mi.uordblks / 2**20, "heap_free": mi.fordblks / 2**20,
            "mmapped": mi.hblkhd / 2**20}


def parse_plan(text: str) -> list[int]:
    """``"300:3,898/899:4"`` -> ``[300, 300, 300, 898, 899, 898, 899]``."""
    out: list[int] = []
    for item in filter(None, (x.strip() for x in text.split(","))):
        stages, sep, reps = item.partition(":")
        n = int(reps) if sep else 1
        ks = [int(k) for k in stages.split("/")]
        if n < 0 or not ks or min(ks) < 0:
            raise ValueError(f"plan item {item!r}: expected K:R or A/B:R")
        out += [ks[i % len(ks)] for i in range(n)]
    return out


def _default_fleet() -> Path | None:
    from .service import REPLAY_CACHE

    found = sorted(REPLAY_CACHE.glob("*_r*_s*_sp*_st*"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def _rss() -> float:
    from remmerg.node.memory import rss_mib

    return rss_mib() or float("nan")


def run(fleet: Path, robots: int, plan: list[int], *, every: int = 5, trace: int = 0,
        trim: bool = False, out: Any = sys.stdout) -> list[dict[str, Any]]:
    """Run ``plan`` (one stage per iteration) on the first ``robots`` of ``fleet``;
    the sampled rows (also printed as JSON lines on ``out``)."""
    from remmerg.node.memory import malloc_trim
    from remmerg.node.merge_service import MergeService

    from remmerg.codec.wire import encode_map
    from remmerg.maps.mapio import read_map

    names = sorted(d.name for d in fleet.iterdir() if d.is_dir() and d.name.startswith("robot"))
    names = names[:robots]
    stages = {n: sorted((fleet / n).glob("stage_*.yaml")) for n in names}  # K: the K-th file
    if trace:
        tracemalloc.start(trace)
    work = Path(tempfile.mkdtemp(prefix="remmerg-bench-memory-"))
    # the engine parameters of `remmerg merger` without flags
    params = {"hset": 16, "d_max": 2, "threshold": 0.95, "adaptive": True, "merger": "hough",
              "t_max": 1.0}
    node = MergeService("bench", "merger", state=work / "merger.state", t_max=1.0,
                        params=params)
    for name in names:
        node.on_liveliness(f"remmerg/bench/alive/robot/{name}", "put")
    node.activate()
    version = dict.fromkeys(names, 0)
    digest: dict[str, bytes] = {}
    rows: list[dict[str, Any]] = []
    first: Any = None
    cpu0 = time.process_time()
    trim_cpu = 0.0
    for i, k in enumerate(plan, 1):
        fed = 0
        for name in names:
            grid = read_map(stages[name][k])
            d = hashlib.blake2b(grid.logodds.tobytes(), digest_size=16).digest()
            if digest.get(name) == d:
                continue
            digest[name], version[name] = d, version[name] + 1
            fed += 1
            node.on_map(f"remmerg/bench/map/{name}",
                        encode_map(name, version[name], grid, fleet="bench", stamp=time.time()))
            del grid
        node._dirty = True  # iterate even on unchanged maps, as the idle timer does
        node.step(time.monotonic())
        if trim:
            c0 = time.thread_time()
            malloc_trim()
            trim_cpu += time.thread_time() - c0
        if i % every and i != len(plan):
            continue
        e = node.engine
        row: dict[str, Any] = {"iteration": i, "stage": k, "maps_fed": fed,
                               "cpu_s": round(time.process_time() - cpu0, 1),
                               "trim_cpu_s": round(trim_cpu, 2),
                               "page_faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt,
                               "rss": round(_rss(), 1),
                               **{key: round(v, 1) for key, v in _mallinfo().items()},
                               "held": node.held_mib(), "hypotheses": len(e.tree.hypotheses),
                               "largest": e.summary()["largest"], "rejected": len(e.rejected),
                               "history": len(e.history),
                               "load": round(os.getloadavg()[0], 1)}
        if trace:
            gc.collect()
            row["traced"] = round(tracemalloc.get_traced_memory()[0] / 2**20, 1)
            snap = tracemalloc.take_snapshot()
            if first is None:
                first = snap
            row["_snap"] = snap
        rows.append(row)
        print(json.dumps({k2: v for k2, v in row.items() if not k2.startswith("_")}),
              file=out, flush=True)
    if trace and len(rows) >= 2:
        print("\nallocation sites that grew most between the first and the last sample:",
              file=out)
        for s in rows[-1]["_snap"].compare_to(first, "lineno")[:12]:
            print(f"  {s.size_diff / 2**20:+8.2f} MiB {s.count_diff:+6d} blocks "
                  f"(now {s.size / 2**20:.2f} MiB in {s.count}): {s.traceback[0]}", file=out)
        tracemalloc.stop()
    for r in rows:
        r.pop("_snap", None)
    shutil.rmtree(work, ignore_errors=True)  # the state file of the run
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--fleet", type=Path, default=None,
                   help="a recorded fleet (DIR/ROBOT/stage_KKK.yaml); default: the newest "
                        "recording of tools/bench service --robots-from replay")
    p.add_argument("--robots", type=int, default=64, help="its first N robots (default 64)")
    p.add_argument("--plan", default=DEFAULT_PLAN,
                   help="stages per iteration: K:R and A/B/...:R items (default: stage 320 "
                        "12 times, then 340, 360, ..., 620 twice each: the second half of a "
                        "10-minute tools/bench service run)")
    p.add_argument("--every", type=int, default=5, help="sample every N iterations")
    p.add_argument("--trace", type=int, default=0, metavar="FRAMES",
                   help="tracemalloc with this many frames (slower; 0: off)")
    p.add_argument("--malloc-trim", action="store_true", help="malloc_trim after every iteration")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON list at the end")
    a = p.parse_args(argv)
    fleet = a.fleet or _default_fleet()
    if fleet is None or not fleet.is_dir():
        print("tools/bench memory: no recorded fleet; give --fleet or record one with "
              "tools/bench service --robots-from replay", file=sys.stderr)
        return 2
    try:
        plan = parse_plan(a.plan)
    except ValueError as exc:
        print(f"tools/bench memory: {exc}", file=sys.stderr)
        return 2
    rows = run(fleet, a.robots, plan, every=max(1, a.every), trace=a.trace, trim=a.malloc_trim)
    if a.json:
        print(json.dumps(rows))
    return 0
