"""Benchmark of the distributed service: end-to-end latency, bytes on the wire, merger CPU.

``tools/bench service [--robots 4,16,32] [--duration 40] [--speed 2]`` starts, for
each fleet size, one merger process and N simulated robot node processes (the
``remmerg demo`` set-up, headless, on loopback), and subscribes itself like a
viewer. For every robot map version it measures

* **to tree**: from the robot's publication (the map message's ``stamp``) to the
  arrival of the first tree version whose ``map_versions`` includes it;
* **to global map**: the same, until this subscriber has rebuilt the global maps
  of that tree (``render_roots`` over the latest maps it holds);

plus the bytes of each map message (and what raw float32 cells would weigh), and
the merger's CPU time per iteration (from /proc: user + system time of the merger
process over its iteration count), the merge attempts made in the window, and how
many iterations the merger ended early
for a new map (``--map-wait``; only with an engine that has the ``should_stop`` hook). The first ``--warmup`` seconds are skipped.
All processes share this machine's two cores, so latencies include queueing
behind the merger's work: they are what a fleet of this size sees here.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "run_size"]


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Probe:
    """The benchmark's subscriber: map stamps, tree arrivals, rebuild times."""

    def __init__(self, session: Any, fleet: str, warmup_until: float) -> None:
        from remmerg.node.session import Mailbox

        from remmerg.codec.keys import map_key, tree_key

        self.box = Mailbox(limit=100_000)
        self.warmup_until = warmup_until
        self.stamps: dict[tuple[str, int], float] = {}
        self.sizes: list[int] = []
        self.raw: list[int] = []
        self.maps: dict[str, Any] = {}
        self.pending: set[tuple[str, int]] = set()
        self.to_tree: list[float] = []
        self.to_map: list[float] = []
        self.trees = 0
        self.last_tree: Any = None
        self.subs = [session.declare_subscriber(map_key(fleet), self.box.on_sample),
                     session.declare_subscriber(tree_key(fleet), self.box.on_sample)]

    def pump(self, timeout: float) -> None:
        from remmerg.codec.wire import decode_map, decode_tree

        self.box.wait(timeout)
        for key, payload in self.box.take()[0]:
            now = time.time()
            if key.endswith("/tree"):
                self._tree(decode_tree(payload), now)
                continue
            m = decode_map(payload)
            self.maps[m.robot] = m
            if m.stamp >= self.warmup_until:
                self.stamps[(m.robot, m.version)] = m.stamp
                self.pending.add((m.robot, m.version))
                self.sizes.append(len(payload))
                self.raw.append(4 * m.grid.logodds.size)

    def _tree(self, tree: Any, received: float) -> None:
        from remmerg.maps.render import render_roots

        self.trees += 1
        self.last_tree = tree
        done = {(r, v) for (r, v) in self.pending if tree.map_versions.get(r, -1) >= v}
        if not done:
            return
        render_roots(tree.summary(), {r: m.grid for r, m in self.maps.items()})
        rebuilt = time.time()
        for rv in done:
            self.to_tree.append(received - self.stamps[rv])
            self.to_map.append(rebuilt - self.stamps[rv])
        self.pending -= done


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _memory(launcher: Any) -> tuple[float, float]:
    """(merger RSS, mean robot RSS) in MiB."""
    procs = launcher.procs
    robots = [_rss_mb(p.pid) for name, p in procs if name.startswith("robot")]
    return _rss_mb(procs[0][1].pid), sum(robots) / max(1, len(robots))


def _worker_computed(work: Path, k: int) -> int:
    total = 0
    for i in range(k):
        try:
            total += int(json.loads((work / "status" / f"worker{i}.json").read_text())["computed"])
        except (OSError, ValueError, KeyError):
            pass
    return total


def run_size(n: int, *, duration: float, warmup: float, speed: float, t_max: float,
             world: str | None, workers: int = 0) -> dict[str, Any]:
    """Run one fleet of ``n`` robots; returns the measured figures."""
    from remmerg.node.session import ZenohOptions, open_session
    from remmerg.tools.demo import FLEET, DemoConfig, Launcher, _start_fleet, default_world

    cfg = DemoConfig(world=world, robots=n, headless=True, duration=duration, out=None, seed=0,
                     speed=speed, port=0, t_max=t_max, spread=None, param=[])
    work = Path(tempfile.mkdtemp(prefix=f"remmerg-bench-{n}-"))
    for d in ("state", "status"):
        (work / d).mkdir()
    launcher = Launcher(work)
    try:
        join, endpoints = _start_fleet(cfg, world or default_world(), work, launcher)
        for i in range(workers):
            launcher.start(f"worker{i}", ["worker", "--id", f"w{i}", "--status",
                                          str(work / "status" / f"worker{i}.json"), *join])
        opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=endpoints, fleet=FLEET)
        with open_session(opts) as session:
            probe = Probe(session, FLEET, time.time() + warmup)
            merger_pid = launcher.procs[0][1].pid
            end = time.monotonic() + warmup + duration
            cpu0, it0, att0, stop0, done0, mem0 = None, 0, 0, 0, 0, (0.0, 0.0)
            while time.monotonic() < end:
                probe.pump(0.2)
                if cpu0 is None and time.time() >= probe.warmup_until:
                    cpu0, it0 = _cpu_seconds(merger_pid), _iterations(work)
                    att0, stop0 = _iterations(work, "attempts"), _iterations(work, "stopped_early")
                    done0, mem0 = _worker_computed(work, workers), _memory(launcher)
            mem1 = _memory(launcher)
            done = _worker_computed(work, workers) - done0
            used = _work_used(work)
            cpu = _cpu_seconds(merger_pid) - (cpu0 or 0.0)
            iters = _iterations(work) - it0
            errors = _iterations(work, "iteration_errors")
            stopped = _iterations(work, "stopped_early") - stop0
            attempts = _iterations(work, "attempts") - att0
    except BaseException:
        launcher.stop_all()
        print(f"bench service: the fleet's logs and status files are kept in {work}",
              file=sys.stderr)
        raise
    launcher.stop_all()
    shutil.rmtree(work, ignore_errors=True)  # a finished run leaves nothing behind
    return {"robots": n, **_figures(probe), "iterations": iters,
            "cpu_per_iter": cpu / iters if iters else float("nan"),
            "merger_cpu_share": cpu / duration, "errors": errors, "stopped_early": stopped,
            "attempts": attempts, "workers": workers, "worker_merges": done,
            "worker_merges_per_s": done / duration / max(1, workers), "work_used": used,
            "merger_mb": (mem0[0], mem1[0]), "robot_mb": (mem0[1], mem1[1])}


def _figures(probe: Probe) -> dict[str, Any]:
    """What the subscriber measured."""
    last = probe.last_tree
    return {"updates": len(probe.sizes), "reflected": len(probe.to_tree),
            "bytes_p50": _pct([float(s) for s in probe.sizes], 0.5),
            "raw_p50": _pct([float(s) for s in probe.raw], 0.5),
            "tree_p50": _pct(probe.to_tree, 0.5), "tree_p95": _pct(probe.to_tree, 0.95),
            "tree_max": max(probe.to_tree, default=float("nan")),
            "map_p50": _pct(probe.to_map, 0.5), "map_p95": _pct(probe.to_map, 0.95),
            "trees": probe.trees, "load": float(Path("/proc/loadavg").read_text().split()[0]),
            "largest": None if last is None else last.largest}


def _work_used(work: Path) -> dict[str, int]:
    try:
        w = json.loads((work / "status" / "merger.json").read_text()).get("work", {})
    except (OSError, ValueError):
        return {}
    return {k: v for k, v in w.items() if isinstance(v, int) and v}


def _iterations(work: Path, field: str = "iterations") -> int:
    try:
        return int(json.loads((work / "status" / "merger.json").read_text())[field])
    except (OSError, ValueError, KeyError):
        return 0


def _work_table(rows: list[dict[str, Any]]) -> str:
    """Latency, CPU and memory per fleet size and worker count."""
    lines = ["| robots | workers | to tree p50 / p95 (s) | merger CPU share | merge attempts "
             "| by workers (per worker / s) | merger RSS MiB start -> end | robot RSS MiB "
             "start -> end | largest | load avg |", "|" + "---|" * 10]
    for r in rows:
        m0, m1 = r["merger_mb"]
        q0, q1 = r["robot_mb"]
        lines.append(
            f"| {r['robots']} | {r['workers']} | {r['tree_p50']:.2f} / {r['tree_p95']:.2f} | "
            f"{100 * r['merger_cpu_share']:.0f} % | {r['attempts']} | {r['worker_merges']} "
            f"({r['worker_merges_per_s']:.2f}) | {m0:.0f} -> {m1:.0f} | {q0:.0f} -> {q1:.0f} | "
            f"{r['largest']} | {r['load']:.1f} |")
    return "\n".join(lines)


def _table(rows: list[dict[str, Any]]) -> str:
    head = ("| robots | partial trees | map wait (s) | map updates | reflected | bytes/update p50 (raw f32) "
            "| to tree p50 / p95 / max (s) | to global map p50 / p95 (s) | merger CPU / iteration (ms) "
            "| merger CPU share | merge attempts | trees | largest | failed iterations | stopped early "
            "| load avg |")
    lines = [head, "|" + "---|" * 16]
    for r in rows:
        lines.append(
            f"| {r['robots']} | {r.get('partial', 'on')} | {r.get('map_wait', '-')} | {r['updates']} | "
            f"{r['reflected']} | {r['bytes_p50']:.0f} ({r['raw_p50']:.0f}) | "
            f"{r['tree_p50']:.2f} / {r['tree_p95']:.2f} / {r['tree_max']:.2f} | "
            f"{r['map_p50']:.2f} / {r['map_p95']:.2f} | {1000 * r['cpu_per_iter']:.0f} | "
            f"{100 * r['merger_cpu_share']:.0f} % | {r.get('attempts', '-')} | {r['trees']} | {r['largest']} | "
            f"{r['errors']} | {r['stopped_early']} | {r['load']:.1f} |")
    return "\n".join(lines)


def codec_rows(paths: list[Path]) -> list[dict[str, Any]]:
    """Bytes on the wire of real maps: q8z (default), f32z (lossless), raw float32."""
    from remmerg.codec.wire import decode_map, encode_map
    from remmerg.maps.mapio import read_map

    rows = []
    for path in paths:
        g = read_map(path)
        row: dict[str, Any] = {"map": path.stem, "cells": g.logodds.size, "raw": 4 * g.logodds.size}
        for name, lossless in (("q8z", False), ("f32z", True)):
            t0 = time.perf_counter()
            data = encode_map("r", 1, g, stamp=0.0, lossless=lossless)
            t1 = time.perf_counter()
            decode_map(data)
            row[name] = (len(data), 1000 * (t1 - t0), 1000 * (time.perf_counter() - t1))
        rows.append(row)
    return rows


def _codec_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| map | cells | raw float32 (B) | q8z bytes (encode / decode ms) | f32z bytes (encode / decode ms) |",
             "|---|---|---|---|---|"]
    for r in rows:
        q, f = r["q8z"], r["f32z"]
        lines.append(f"| {r['map']} | {r['cells']} | {r['raw']} | {q[0]} ({q[1]:.1f} / {q[2]:.1f}) | "
                     f"{f[0]} ({f[1]:.1f} / {f[2]:.1f}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tools/bench service``."""
    p = argparse.ArgumentParser(prog="tools/bench service", description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", default="4,16,32", help="comma-separated fleet sizes")
    p.add_argument("--duration", type=float, default=40.0, help="measured seconds per size")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds skipped at start")
    p.add_argument("--speed", type=float, default=2.0, help="simulated seconds per wall second")
    p.add_argument("--t-max", type=float, default=1.0, help="merger time budget per iteration")
    p.add_argument("--world", default=None, help="world map (default: the demo's)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON too")
    p.add_argument("--compare", action="store_true",
                   help="run each size with the merger's partial trees off, then on")
    p.add_argument("--map-wait", default=None, metavar="S[,S...]",
                   help="the merger's --map-wait (env REMMERG_MAP_WAIT); several values: one run each")
    p.add_argument("--workers", default="0", metavar="K[,K...]",
                   help="`remmerg worker` processes beside the merger; several values: one run each")
    p.add_argument("--codec", nargs="*", type=Path, default=None, metavar="MAP.yaml",
                   help="only the wire-size table of these maps (default: ../shared/maps)")
    a = p.parse_args(argv)
    if a.codec is not None:
        from remmerg.tools.demo import default_world

        paths = a.codec or sorted(Path(default_world()).parents[1].glob("*/*.yaml"))
        print(_codec_table(codec_rows(paths)))
        return 0
    rows = _runs(a)
    print(_table(rows))
    print()
    print(_work_table(rows))
    if a.json:
        print(json.dumps(rows))
    return 0


def _runs(a: argparse.Namespace) -> list[dict[str, Any]]:
    """One run per fleet size, partial-trees mode and map wait."""
    rows: list[dict[str, Any]] = []
    modes = ("off", "on") if a.compare else (os.environ.get("REMMERG_PARTIAL_TREES", "on"),)
    waits = a.map_wait.split(",") if a.map_wait else [os.environ.get("REMMERG_MAP_WAIT", "0.25")]
    runs = [(m, w, int(k)) for m in modes for w in waits for k in a.workers.split(",")]
    for n in (int(x) for x in a.robots.split(",")):
        for mode, wait, k in runs:
            print(f"bench service: {n} robots, partial trees {mode}, map wait {wait}, "
                  f"{k} workers ...", file=sys.stderr, flush=True)
            os.environ["REMMERG_PARTIAL_TREES"] = mode  # read by the merger process
            os.environ["REMMERG_MAP_WAIT"] = str(float(wait))
            rows.append({**run_size(n, duration=a.duration, warmup=a.warmup, speed=a.speed,
                                    t_max=a.t_max, world=a.world, workers=k), "partial": mode,
                         "map_wait": wait})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)  # kept should a later size fail
    return rows


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    sys.exit(main())
