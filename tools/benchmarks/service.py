"""Benchmark of the distributed service: end-to-end latency, bytes on the wire, merger CPU.

``tools/bench service [--robots 4,16,32] [--duration 40] [--speed 2] [--workers 0,1,2]
[--robots-from sim|replay]`` starts, for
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

``--robots-from replay`` replaces the N robot processes (each simulating and
mapping: 64 of them fill two cores) by **one** ``remmerg robot --replay-fleet``
process that publishes N robots' recorded maps, each on its own key with its own
versions, queryable and liveliness token, as N nodes would; the merger cannot tell.
The fleet is recorded once, outside the timed window, and kept in
``/tmp/remmerg-bench-fleets/replay/``: ``tools.dataset.make_fleet`` of the
largest ``--robots`` in the world (default: the demo's), a stage per second of
the run (at least 900 s), the robots simulated at ``--speed`` simulated seconds
per second; a smaller fleet replays its first N robots. Each robot publishes a
new stage every second (``--rate 1``, the simulated robots' cadence), the robots
spread over the second. What is then measured is the merger and the workers.

Every ``--sample`` seconds of the measured window the RSS and CPU time of the
merger, the workers and the robot processes are read from /proc; the work table
gives memory start -> end and its least-squares slope (MiB per 10 minutes), the
CPU share of each (CPU seconds over the window: the reliable figure on a shared
machine), merge attempts per second, merges per second per worker and the CPU
seconds a merge costs a worker and an attempt costs the merger, and the bytes per
second of maps, trees and work requests / replies.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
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

    def __init__(self, session: Any, fleet: str, warmup_until: float, render: bool = True) -> None:
        from remmerg.node.session import Mailbox

        from remmerg.codec.keys import map_key, tree_key

        self.box = Mailbox(limit=100_000)
        self.warmup_until = warmup_until
        self.render = render
        self.stamps: dict[tuple[str, int], float] = {}
        self.sizes: list[int] = []
        self.raw: list[int] = []
        self.maps: dict[str, Any] = {}
        self.pending: set[tuple[str, int]] = set()
        self.to_tree: list[float] = []
        self.to_map: list[float] = []
        self.trees = 0
        self.map_bytes = 0
        self.tree_bytes = 0
        self.tree_msgs = 0
        self.robots = 0  # the fleet's size: when a tree first holds all of them in one
        self.first_map: float | None = None
        self.complete: float | None = None
        self.largest_seen: list[int] = []  # of every tree in the measured window
        self.last_tree: Any = None
        self.subs = [session.declare_subscriber(map_key(fleet), self.box.on_sample),
                     session.declare_subscriber(tree_key(fleet), self.box.on_sample)]

    def pump(self, timeout: float) -> None:
        from remmerg.codec.wire import decode_map, decode_tree

        self.box.wait(timeout)
        for key, payload in self.box.take()[0]:
            now = time.time()
            if key.endswith("/tree"):
                if now >= self.warmup_until:
                    self.tree_bytes += len(payload)
                    self.tree_msgs += 1
                self._tree(decode_tree(payload), now)
                continue
            m = decode_map(payload)
            self.maps[m.robot] = m
            if self.first_map is None:
                self.first_map = now
            if m.stamp >= self.warmup_until:
                self.stamps[(m.robot, m.version)] = m.stamp
                self.pending.add((m.robot, m.version))
                self.sizes.append(len(payload))
                self.map_bytes += len(payload)
                self.raw.append(4 * m.grid.logodds.size)

    def _tree(self, tree: Any, received: float) -> None:
        from remmerg.maps.render import render_roots

        self.trees += 1
        self.last_tree = tree
        if self.complete is None and self.robots and tree.largest >= self.robots:
            self.complete = received
        if received >= self.warmup_until:
            self.largest_seen.append(tree.largest)
        done = {(r, v) for (r, v) in self.pending if tree.map_versions.get(r, -1) >= v}
        if not done:
            return
        if self.render:
            render_roots(tree.summary(), {r: m.grid for r, m in self.maps.items()})
        rebuilt = time.time()
        for rv in done:
            self.to_tree.append(received - self.stamps[rv])
            if self.render:
                self.to_map.append(rebuilt - self.stamps[rv])
        self.pending -= done


def _rss_mb(pid: int) -> float:
    from remmerg.node.memory import rss_mib

    rss = rss_mib(pid)
    return float("nan") if rss is None else rss


def _proc_cpu(pid: int) -> float:
    try:
        return _cpu_seconds(pid)
    except OSError:  # the process ended
        return float("nan")


def _groups(launcher: Any) -> dict[str, list[int]]:
    """Pids of the merger, the workers and the robot processes (sim robots or the replayer)."""
    out: dict[str, list[int]] = {"merger": [], "workers": [], "robots": []}
    for name, p in launcher.procs:
        group = "merger" if name == "merger" else "workers" if name.startswith("worker") else "robots"
        out[group].append(p.pid)
    return out


class Sampler:
    """RSS and CPU seconds of each process group, every ``every`` seconds of the window."""

    def __init__(self, launcher: Any, every: float) -> None:
        self.launcher, self.every = launcher, every
        self.rows: list[dict[str, Any]] = []
        self.probe: Probe | None = None
        self.next = 0.0
        self.t0 = 0.0

    def start(self) -> None:
        self.t0 = time.monotonic()
        self.next = self.t0
        self.poll(force=True)

    def poll(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self.next:
            return
        self.next = now + self.every
        row: dict[str, Any] = {"t": round(now - self.t0, 1)}
        for group, pids in _groups(self.launcher).items():
            row[f"{group}_mb"] = [round(_rss_mb(pid), 1) for pid in pids]
            row[f"{group}_cpu"] = round(sum(_proc_cpu(pid) for pid in pids), 2)
        held = _status_field(self.launcher.workdir, "held_mib")
        if held:
            row["merger_held_mib"] = held
        if self.probe is not None and self.probe.last_tree is not None:
            t = self.probe.last_tree
            row.update(largest=t.largest, rejected=len(t.rejected), history=len(t.history))
        self.rows.append(row)

    def memory(self, group: str) -> tuple[float, float, float]:
        """(start, end, least-squares slope per 10 minutes) of the group's mean RSS, MiB."""
        pts = [(r["t"], sum(r[f"{group}_mb"]) / len(r[f"{group}_mb"]))
               for r in self.rows if r[f"{group}_mb"]]
        if not pts:
            return float("nan"), float("nan"), float("nan")
        if len(pts) < 2:
            return pts[0][1], pts[0][1], float("nan")
        mt = sum(t for t, _ in pts) / len(pts)
        mm = sum(m for _, m in pts) / len(pts)
        var = sum((t - mt) ** 2 for t, _ in pts)
        slope = sum((t - mt) * (m - mm) for t, m in pts) / var if var else float("nan")
        return pts[0][1], pts[-1][1], 600.0 * slope

    def cpu(self, group: str) -> float:
        """CPU seconds the group used between the first and the last sample."""
        return self.rows[-1][f"{group}_cpu"] - self.rows[0][f"{group}_cpu"] if self.rows else 0.0


def _worker_computed(work: Path, k: int) -> int:
    total = 0
    for i in range(k):
        try:
            total += int(json.loads((work / "status" / f"worker{i}.json").read_text())["computed"])
        except (OSError, ValueError, KeyError):
            pass
    return total


REPLAY_CACHE = Path("/tmp/remmerg-bench-fleets/replay")
#: a recording covers at least this many seconds of a run, a stage per second
REPLAY_MIN_SECONDS = 900


def replay_fleet(world: str, robots: int, seconds: float, speed: float, seed: int = 0) -> Path:
    """A recorded fleet of ``robots`` simulated robots in ``world``, a stage per second for
    ``seconds`` (at least REPLAY_MIN_SECONDS) of robots simulated at ``speed``: the
    ``remmerg dataset`` layout, written once (cached; outside any timed window)."""
    from remmerg.tools.common import write_trinary
    from remmerg.tools.dataset import make_fleet

    from remmerg.maps.mapio import read_map

    stages = max(REPLAY_MIN_SECONDS, int(seconds + 0.999))
    name = f"{Path(world).stem}_r{robots}_s{seed}_sp{speed:g}_st{stages}"
    out = REPLAY_CACHE / name
    # a recording of more robots or more stages serves too (its first robots, stages)
    for have in sorted(REPLAY_CACHE.glob(f"{Path(world).stem}_r*_s{seed}_sp{speed:g}_st*")):
        r, st = (int(x) for x in re.findall(r"_r(\d+)_s\d+_sp[^_]+_st(\d+)$", have.name)[0])
        if r >= robots and st >= stages and (have / "truth.json").is_file():
            return have
    tmp = REPLAY_CACHE / f".{name}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    width = len(str(stages - 1))
    print(f"bench service: recording {robots} robots x {stages} stages in {world} "
          f"(once, into {out}) ...", file=sys.stderr, flush=True)
    t0 = time.monotonic()

    def write(k: int, robot: str, grid: Any) -> None:
        write_trinary(grid, tmp / robot / f"stage_{k:0{width}d}.yaml")

    for i in range(robots):
        (tmp / f"robot{i:02d}").mkdir(parents=True)
    try:
        fleet = make_fleet(read_map(world, require_known=True), robots, seed=seed,
                           duration=speed * stages, stages=stages, on_stage=write)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    (tmp / "truth.json").write_text(json.dumps(
        {"world": world, "maps": {n: t.as_dict() for n, t in fleet.truth.items()},
         **fleet.meta}, indent=1) + "\n")
    tmp.rename(out)
    print(f"bench service: recorded in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    return out


def run_size(n: int, *, duration: float, warmup: float, speed: float, t_max: float,
             world: str | None, workers: int = 0, replay: Path | None = None,
             sample: float = 30.0, render: bool = True) -> dict[str, Any]:
    """Run one fleet of ``n`` robots (simulated processes, or ``replay``: one process
    replaying that recorded fleet's first ``n``); returns the measured figures."""
    from remmerg.node.session import ZenohOptions, open_session
    from remmerg.tools.demo import FLEET, DemoConfig, Launcher, _start_fleet, default_world

    cfg = DemoConfig(world=world, robots=0 if replay else n, headless=True, duration=duration,
                     out=None, seed=0, speed=speed, port=0, t_max=t_max, spread=None, param=[])
    work = Path(tempfile.mkdtemp(prefix=f"remmerg-bench-{n}-"))
    for d in ("state", "status"):
        (work / d).mkdir()
    launcher = Launcher(work)
    try:
        join, endpoints = _start_fleet(cfg, world or default_world(), work, launcher)
        if replay is not None:  # where robot 0 would listen: the merger connects there
            launcher.start("replay", [
                "robot", "--replay-fleet", str(replay), "--robots", str(n), "--interval", "1",
                "--rate", "1", "--state-dir", str(work / "state"),
                "--status", str(work / "status" / "replay.json"), "--fleet", FLEET,
                "--no-multicast", "--listen", endpoints[1], "--connect", endpoints[0]])
        for i in range(workers):
            launcher.start(f"worker{i}", ["worker", "--id", f"w{i}", "--status",
                                          str(work / "status" / f"worker{i}.json"), *join])
        opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=endpoints, fleet=FLEET)
        sampler = Sampler(launcher, sample)
        with open_session(opts) as session:
            probe = Probe(session, FLEET, time.time() + warmup, render)
            probe.robots = n
            sampler.probe = probe
            merger_pid = launcher.procs[0][1].pid
            end = time.monotonic() + warmup + duration
            cpu0, it0, att0, stop0, done0, work0, own0 = None, 0, 0, 0, 0, {}, 0.0
            loads: list[list[float]] = []
            while time.monotonic() < end:
                probe.pump(0.2)
                if cpu0 is None and time.time() >= probe.warmup_until:
                    cpu0, it0 = _cpu_seconds(merger_pid), _iterations(work)
                    att0, stop0 = _iterations(work, "attempts"), _iterations(work, "stopped_early")
                    done0, work0 = _worker_computed(work, workers), _work_used(work)
                    sampler.start()
                    own0 = sum(os.times()[:2])
                elif cpu0 is not None:
                    sampler.poll()
                    if len(loads) < len(sampler.rows):
                        loads.append(_load())
            sampler.poll(force=True)
            loads.append(_load())
            own = sum(os.times()[:2]) - own0
            done = _worker_computed(work, workers) - done0
            used = _work_used(work)
            cpu = _cpu_seconds(merger_pid) - (cpu0 or 0.0)
            iters = _iterations(work) - it0
            errors = _iterations(work, "iteration_errors")
            stopped = _iterations(work, "stopped_early") - stop0
            attempts = _iterations(work, "attempts") - att0
            dead = launcher.dead()
    except BaseException:
        launcher.stop_all()
        print(f"bench service: the fleet's logs and status files are kept in {work}",
              file=sys.stderr)
        raise
    launcher.stop_all()
    shutil.rmtree(work, ignore_errors=True)  # a finished run leaves nothing behind
    wcpu = sampler.cpu("workers")
    mem = {g: sampler.memory(g) for g in ("merger", "workers", "robots")}
    window = {k: v - work0.get(k, 0) for k, v in used.items()}
    return {"robots": n, **_figures(probe), "iterations": iters, "work_window": window,
            "to_one_tree_s": None if probe.complete is None or probe.first_map is None
            else probe.complete - probe.first_map,
            "largest_min": min(probe.largest_seen, default=0),
            "all_in_one_share": sum(x >= n for x in probe.largest_seen) / len(probe.largest_seen)
            if probe.largest_seen else float("nan"),
            "robots_from": "replay" if replay else "sim", "duration": duration,
            "cpu_per_iter": cpu / iters if iters else float("nan"),
            "merger_cpu_share": cpu / duration, "errors": errors, "stopped_early": stopped,
            "attempts": attempts, "attempts_per_s": attempts / duration,
            "merger_cpu_per_attempt": cpu / attempts if attempts else float("nan"),
            "workers": workers, "worker_merges": done,
            "worker_merges_per_s": done / duration / max(1, workers), "work_used": used,
            "worker_cpu_share": wcpu / duration / max(1, workers),
            "worker_cpu_per_merge": wcpu / done if done else float("nan"),
            "robots_cpu_share": sampler.cpu("robots") / duration,
            "bench_cpu_share": own / duration,
            "map_bytes_per_s": probe.map_bytes / duration,
            "tree_bytes_per_s": probe.tree_bytes / duration,
            "tree_bytes_mean": probe.tree_bytes / probe.tree_msgs if probe.tree_msgs else float("nan"),
            "map_bytes_mean": probe.map_bytes / len(probe.sizes) if probe.sizes else float("nan"),
            "work_bytes_out_per_s": (used.get("bytes_sent", 0) - work0.get("bytes_sent", 0)) / duration,
            "work_bytes_in_per_s": (used.get("bytes_received", 0)
                                    - work0.get("bytes_received", 0)) / duration,
            "merger_mb": mem["merger"][:2], "robot_mb": mem["robots"][:2],
            "worker_mb": mem["workers"][:2],
            "slope_mb_per_10min": {g: m[2] for g, m in mem.items()},
            "samples": sampler.rows, "loads": loads, "dead": dead}


def _load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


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


def _status_field(work: Path, field: str) -> Any:
    """A field of the merger's status file (None when unreadable)."""
    try:
        return json.loads((work / "status" / "merger.json").read_text()).get(field)
    except (OSError, ValueError, AttributeError):
        return None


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


def _mem(r: dict[str, Any], key: str, group: str) -> str:
    a, b = r[key]
    sl = r["slope_mb_per_10min"][group]
    return "-" if a != a else f"{a:.0f} -> {b:.0f} ({sl:+.1f})"


def _scale_table(rows: list[dict[str, Any]]) -> str:
    """Per fleet size and worker count: CPU shares, rates, per-merge CPU, wire, memory."""
    lines = ["| robots | robots from | workers | s | all in one tree after (s) | to tree p50 / p95 (s) "
             "| CPU share merger / "
             "per worker / robots / subscriber | attempts / s | merges / s per worker | CPU s per worker "
             "merge | merger CPU s per attempt | maps / trees / work out / work in (KB/s) "
             "| merger RSS MiB start -> end (slope / 10 min) | worker RSS | robots RSS | load avg |",
             "|" + "---|" * 16]
    for r in rows:
        one = r.get("to_one_tree_s")
        la = [x[0] for x in (r.get("loads") or [[r["load"]]])]
        w = bool(r["workers"])
        wshare = f"{100 * r['worker_cpu_share']:.0f}" if w else "-"
        wrate = f"{r['worker_merges_per_s']:.2f}" if w else "-"
        wcost = f"{r['worker_cpu_per_merge']:.2f}" if w else "-"
        kb = [r[f] / 1000.0 for f in ("map_bytes_per_s", "tree_bytes_per_s",
                                       "work_bytes_out_per_s", "work_bytes_in_per_s")]
        lines.append(
            f"| {r['robots']} | {r['robots_from']} | {r['workers']} | {r['duration']:.0f} | "
            f"{'-' if one is None else f'{one:.0f}'} | {r['tree_p50']:.2f} / {r['tree_p95']:.2f} | "
            f"{100 * r['merger_cpu_share']:.0f} / {wshare} / {100 * r['robots_cpu_share']:.0f} / "
            f"{100 * r.get('bench_cpu_share', float('nan')):.0f} % | "
            f"{r['attempts_per_s']:.2f} | {wrate} | {wcost} | {r['merger_cpu_per_attempt']:.2f} | "
            + " / ".join(f"{x:.0f}" for x in kb) + " | "
            f"{_mem(r, 'merger_mb', 'merger')} | {_mem(r, 'worker_mb', 'workers')} | "
            f"{_mem(r, 'robot_mb', 'robots')} | {min(la):.1f}-{max(la):.1f} |")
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


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tools/bench service``."""
    p = argparse.ArgumentParser(
        prog="tools/bench service", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="With --robots-from replay one process publishes the recorded maps of N robots\n"
               "(each its own key, versions and liveliness token), so what is measured is the\n"
               "merger and the workers, not N simulators (see the module doc).\n\n"
               "examples:\n"
               "  tools/bench service --robots 4,16,32\n"
               "  nice -n 10 tools/bench service --robots-from replay --robots 16,32,64 "
               "--workers 0,1,2 \\\n      --duration 600 --warmup 20 --no-render --json")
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
    p.add_argument("--robots-from", choices=("sim", "replay"), default="sim",
                   help="sim: a simulating robot process per robot (the demo's); replay: one "
                        "process replaying a recorded fleet's maps, each robot on its own key "
                        "(recorded once, cached in /tmp/remmerg-bench-fleets/replay)")
    p.add_argument("--no-render", dest="render", action="store_false",
                   help="the subscriber does not rebuild the global maps (no 'to global map' "
                        "figures; its CPU stays off the merger's cores)")
    p.add_argument("--sample", type=float, default=30.0, metavar="S",
                   help="seconds between memory / CPU samples of the processes (default 30)")
    p.add_argument("--codec", nargs="*", type=Path, default=None, metavar="MAP.yaml",
                   help="only the wire-size table of these maps (default: ../shared/maps)")
    a = p.parse_args(argv)
    # SIGTERM or SIGINT (ignored by default in a background job) end the run as Ctrl-C
    # does: the fleet's processes are stopped by pid, the logs kept.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _interrupt)
    if a.codec is not None:
        from remmerg.tools.demo import default_world

        paths = a.codec or sorted(Path(default_world()).parents[1].glob("*/*.yaml"))
        print(_codec_table(codec_rows(paths)))
        return 0
    rows = _runs(a)
    print(_table(rows))
    print()
    print(_work_table(rows))
    print()
    print(_scale_table(rows))
    if a.json:
        print(json.dumps(rows))
    return 0


def _runs(a: argparse.Namespace) -> list[dict[str, Any]]:
    """One run per fleet size, partial-trees mode and map wait."""
    rows: list[dict[str, Any]] = []
    modes = ("off", "on") if a.compare else (os.environ.get("REMMERG_PARTIAL_TREES", "on"),)
    waits = a.map_wait.split(",") if a.map_wait else [os.environ.get("REMMERG_MAP_WAIT", "0.25")]
    runs = [(m, w, int(k)) for m in modes for w in waits for k in a.workers.split(",")]
    sizes = [int(x) for x in a.robots.split(",")]
    replay = None
    if a.robots_from == "replay":
        from remmerg.tools.demo import default_world

        replay = replay_fleet(a.world or default_world(), max(sizes),
                              a.warmup + a.duration + 60.0, a.speed)
    for n in sizes:
        for mode, wait, k in runs:
            print(f"bench service: {n} robots, partial trees {mode}, map wait {wait}, "
                  f"{k} workers ...", file=sys.stderr, flush=True)
            os.environ["REMMERG_PARTIAL_TREES"] = mode  # read by the merger process
            os.environ["REMMERG_MAP_WAIT"] = str(float(wait))
            rows.append({**run_size(n, duration=a.duration, warmup=a.warmup, speed=a.speed,
                                    t_max=a.t_max, world=a.world, workers=k, replay=replay,
                                    sample=a.sample, render=a.render), "partial": mode,
                         "map_wait": wait})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)  # kept should a later size fail
    return rows


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    sys.exit(main())
